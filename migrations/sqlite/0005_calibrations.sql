-- posetrack schema, version 5: sensor-to-segment calibrations (issue 10, item 4).
--
-- A calibration belongs to a subject and is numbered per subject (version 1, 2, ...) as models
-- are; it is immutable once stored. `body` is the engine's calibration JSON
-- (src/core/calibration.rs, `Calibration::to_json`), stored whole and served as it is.
-- `session_id` is the session it was computed from (NULL for an uploaded one, or once that
-- session is deleted: the calibration stays).

CREATE TABLE calibrations (
    id          INTEGER PRIMARY KEY,
    subject_id  INTEGER NOT NULL REFERENCES subjects (id) ON DELETE CASCADE,
    version     INTEGER NOT NULL,
    session_id  INTEGER REFERENCES sessions (id) ON DELETE SET NULL,
    source      TEXT    NOT NULL CHECK (source IN ('session', 'upload')),
    -- JSON: what the calibrate request asked (intervals, accept_warnings); '{}' for an upload
    options     TEXT    NOT NULL DEFAULT '{}',
    digest      TEXT    NOT NULL,              -- SHA-256 of body, hex
    body        TEXT    NOT NULL,
    created_at  INTEGER NOT NULL,
    UNIQUE (subject_id, version)
);
CREATE INDEX calibrations_session ON calibrations (session_id);

-- The calibration applied to a stored session when it is trained on or evaluated (at most one
-- per session). A link table rather than a column on `sessions`, so the session rows and their
-- summaries stay as they were; deleting either side removes the link.
CREATE TABLE session_calibrations (
    session_id      INTEGER PRIMARY KEY REFERENCES sessions (id) ON DELETE CASCADE,
    calibration_id  INTEGER NOT NULL REFERENCES calibrations (id) ON DELETE CASCADE,
    attached_at     INTEGER NOT NULL
);
CREATE INDEX session_calibrations_calibration ON session_calibrations (calibration_id);

-- The subject's active calibration (none until one is activated: unlike models, there is no
-- "newest" default, since applying a calibration nobody chose would be wrong for sensors that
-- already read segment orientations).
CREATE TABLE active_calibrations (
    subject_id      INTEGER PRIMARY KEY REFERENCES subjects (id) ON DELETE CASCADE,
    calibration_id  INTEGER NOT NULL REFERENCES calibrations (id) ON DELETE CASCADE,
    updated_at      INTEGER NOT NULL
);
