-- posetrack schema, version 1. Times are Unix milliseconds (created_at) or the stream's own
-- seconds (t). JSON columns hold the engine's serde forms.

CREATE TABLE tokens (
    id          INTEGER PRIMARY KEY,
    hash        TEXT    NOT NULL UNIQUE,      -- SHA-256 of the token, hex
    role        TEXT    NOT NULL CHECK (role IN ('admin', 'analyst', 'operator', 'gateway')),
    label       TEXT,
    created_at  INTEGER NOT NULL
);

CREATE TABLE subjects (
    id               INTEGER PRIMARY KEY,
    name             TEXT    NOT NULL,
    metadata         TEXT    NOT NULL DEFAULT '{}',
    segment_lengths  TEXT,                     -- JSON SegmentLengths or NULL
    active_version   INTEGER,                  -- NULL: the newest model
    created_at       INTEGER NOT NULL,
    updated_at       INTEGER NOT NULL
);

-- The subjects a gateway token may stream for.
CREATE TABLE token_subjects (
    token_id    INTEGER NOT NULL REFERENCES tokens (id) ON DELETE CASCADE,
    subject_id  INTEGER NOT NULL REFERENCES subjects (id) ON DELETE CASCADE,
    PRIMARY KEY (token_id, subject_id)
);

CREATE TABLE sessions (
    id                INTEGER PRIMARY KEY,
    subject_id        INTEGER NOT NULL REFERENCES subjects (id) ON DELETE CASCADE,
    name              TEXT    NOT NULL,
    source            TEXT    NOT NULL,        -- json | csv | bvh | asf_amc
    frames            INTEGER NOT NULL,
    duration_s        REAL    NOT NULL,
    devices           TEXT    NOT NULL,        -- JSON array of device names
    distance_m        REAL,                    -- NULL without ground truth
    has_ground_truth  INTEGER NOT NULL,
    has_acceleration  INTEGER NOT NULL,
    digest            TEXT    NOT NULL,        -- SHA-256 of the session JSON, hex
    body              TEXT    NOT NULL,        -- the session JSON, as the engine writes it
    created_at        INTEGER NOT NULL
);
CREATE INDEX sessions_subject ON sessions (subject_id);

CREATE TABLE models (
    id          INTEGER PRIMARY KEY,
    subject_id  INTEGER NOT NULL REFERENCES subjects (id) ON DELETE CASCADE,
    version     INTEGER NOT NULL,
    params      TEXT    NOT NULL,              -- JSON TrainParams
    summary     TEXT    NOT NULL,              -- JSON TrainingSummary
    digest      TEXT    NOT NULL,              -- SHA-256 over the training sessions' digests
    body        TEXT    NOT NULL,              -- JSON TranslationModel
    job_id      INTEGER,
    created_at  INTEGER NOT NULL,
    UNIQUE (subject_id, version)
);

-- A session used by a model cannot be deleted while the model exists.
CREATE TABLE model_sessions (
    model_id    INTEGER NOT NULL REFERENCES models (id) ON DELETE CASCADE,
    session_id  INTEGER NOT NULL REFERENCES sessions (id) ON DELETE RESTRICT,
    position    INTEGER NOT NULL,
    PRIMARY KEY (model_id, session_id)
);

CREATE TABLE jobs (
    id             INTEGER PRIMARY KEY,
    subject_id     INTEGER NOT NULL REFERENCES subjects (id) ON DELETE CASCADE,
    status         TEXT    NOT NULL CHECK (status IN ('queued', 'running', 'done', 'failed')),
    progress       REAL    NOT NULL DEFAULT 0,
    stage          TEXT,
    error          TEXT,
    request        TEXT    NOT NULL,           -- JSON: session ids and parameters
    model_version  INTEGER,
    created_at     INTEGER NOT NULL,
    updated_at     INTEGER NOT NULL
);

CREATE TABLE evaluations (
    id             INTEGER PRIMARY KEY,
    subject_id     INTEGER NOT NULL REFERENCES subjects (id) ON DELETE CASCADE,
    model_version  INTEGER NOT NULL,
    request        TEXT    NOT NULL,
    result         TEXT    NOT NULL,           -- JSON EvaluationResult
    created_at     INTEGER NOT NULL
);
CREATE INDEX evaluations_subject ON evaluations (subject_id);

CREATE TABLE streams (
    id             TEXT    PRIMARY KEY,        -- random, given to the gateway
    subject_id     INTEGER NOT NULL REFERENCES subjects (id) ON DELETE CASCADE,
    model_version  INTEGER NOT NULL,
    closed         INTEGER NOT NULL DEFAULT 0, -- 1 once the gateway closed it: no resume
    created_at     INTEGER NOT NULL
);

CREATE TABLE estimates (
    id          INTEGER PRIMARY KEY,
    stream_id   TEXT    NOT NULL REFERENCES streams (id) ON DELETE CASCADE,
    seq         INTEGER NOT NULL,
    subject_id  INTEGER NOT NULL,
    t           REAL    NOT NULL,
    x           REAL    NOT NULL,
    y           REAL    NOT NULL,
    z           REAL    NOT NULL,
    heading     REAL    NOT NULL,
    cluster     INTEGER,
    gap         INTEGER NOT NULL,
    UNIQUE (stream_id, seq)
);
CREATE INDEX estimates_subject_t ON estimates (subject_id, t);
