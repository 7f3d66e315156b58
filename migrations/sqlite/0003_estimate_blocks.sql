-- posetrack schema, version 3: estimates stored in blocks (the throughput issue).
--
-- Version 1 stored one row per estimate with two indexes over a text stream id: about 36 us of
-- writer CPU and 157 bytes of disk per estimate. Now the writer gathers each stream's estimates
-- for a short while and stores them as one row per block (consecutive seqs of one stream, at
-- most 256 estimates and 10 s of stream time), the estimates packed in a BLOB (see
-- src/storage/estimates.rs for the layout). The rows are appended (an integer primary key in
-- insertion order, so pages fill completely), and the two indexes have one entry per block.
-- Existing version-1 rows are converted by the service when it opens the database (SQL cannot
-- write a REAL's bytes), after which the old table is dropped.

-- A small integer key per stream (the text id stays the public one).
ALTER TABLE streams ADD COLUMN num INTEGER;
UPDATE streams SET num = rowid;
CREATE UNIQUE INDEX streams_num ON streams (num);
-- Unix ms of the stream's last durable write (NULL until one): the newest stream of a subject
-- gives its latest position at start-up without reading any estimate but that one.
ALTER TABLE streams ADD COLUMN updated_at INTEGER;
CREATE INDEX streams_subject_updated ON streams (subject_id, updated_at);

CREATE TABLE estimate_blocks (
    id          INTEGER PRIMARY KEY,
    stream      INTEGER NOT NULL REFERENCES streams (num) ON DELETE CASCADE,
    first_seq   INTEGER NOT NULL,
    n           INTEGER NOT NULL CHECK (n >= 1 AND n <= 256),
    subject_id  INTEGER NOT NULL,
    t_first     REAL    NOT NULL,              -- t of the first and last estimate
    t_last      REAL    NOT NULL,
    data        BLOB    NOT NULL,              -- n packed estimates, 45 bytes each
    UNIQUE (stream, first_seq)
);
-- History by time; covering (with the stream), so a range is counted without reading blocks.
CREATE INDEX estimate_blocks_subject_t ON estimate_blocks (subject_id, t_first, t_last, n, stream);
