-- posetrack schema, version 4: the results of track jobs (tracking a stored session, with or
-- without optical positions, offline).
--
-- A track job is a row of `jobs` like a training job (its request JSON says `"kind": "track"`);
-- its result is one row here, keyed by the job, written when the job finishes (a job run again
-- after a restart replaces it). `body` is the track's JSON form (src/formats/track.rs), served
-- as it is for `format=json`; CSV and GeoJSON are written from it on request. The summary
-- columns let the subject's list be read without parsing a body.

CREATE TABLE tracks (
    job_id          INTEGER PRIMARY KEY REFERENCES jobs (id) ON DELETE CASCADE,
    subject_id      INTEGER NOT NULL REFERENCES subjects (id) ON DELETE CASCADE,
    -- NULL once the session is deleted (the track stays).
    session_id      INTEGER REFERENCES sessions (id) ON DELETE SET NULL,
    session_name    TEXT    NOT NULL,
    model_version   INTEGER NOT NULL,
    calibration_id  INTEGER,
    -- JSON [lat, lon, height] of the start, when the request gave one (the GeoJSON default).
    origin          TEXT,
    frames          INTEGER NOT NULL,
    duration_s      REAL    NOT NULL,
    path_length_m   REAL    NOT NULL,
    gaps            INTEGER NOT NULL,
    body            TEXT    NOT NULL,
    created_at      INTEGER NOT NULL
);
CREATE INDEX tracks_subject ON tracks (subject_id, job_id);
