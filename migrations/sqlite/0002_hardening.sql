-- posetrack schema, version 2: durable stream checkpoints, idempotent creation, and the first
-- admin token's "shown" state.

-- What `open` asked for (JSON {"initial_position", "initial_heading"}), so a stream with no
-- stored estimate yet can be rebuilt after a restart exactly as it was opened.
ALTER TABLE streams ADD COLUMN initial TEXT;
-- Every estimate of the stream with seq <= durable_seq is stored; -1 when none is.
ALTER TABLE streams ADD COLUMN durable_seq INTEGER NOT NULL DEFAULT -1;
-- JSON TrackerState after the estimate durable_seq (written in the same transaction as it).
ALTER TABLE streams ADD COLUMN checkpoint TEXT;

-- 1 for the first admin token until its secret has been printed; a start that finds one
-- replaces it (the secret is not stored, so an unprinted token could never be used).
ALTER TABLE tokens ADD COLUMN unshown INTEGER NOT NULL DEFAULT 0;

-- Idempotency-Key records: per token and key, the request's fingerprint, what it created (set in
-- the creating transaction, so a crash between commit and response cannot lose it), and the
-- first answer once it was sent. Kept for 24 hours.
CREATE TABLE idempotency (
    token_id     INTEGER NOT NULL REFERENCES tokens (id) ON DELETE CASCADE,
    key          TEXT    NOT NULL,
    route        TEXT    NOT NULL,
    fingerprint  TEXT    NOT NULL,             -- SHA-256 of method, route and body, hex
    resource     TEXT,                         -- JSON: the created resource's ids
    status       INTEGER,                      -- the first answer's status, once sent
    response     TEXT,                         -- and its body
    created_at   INTEGER NOT NULL,
    PRIMARY KEY (token_id, key)
);
CREATE INDEX idempotency_created ON idempotency (created_at);
