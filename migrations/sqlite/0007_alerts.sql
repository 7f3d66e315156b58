-- Safety alerts (issue 13): one row per alert, raised by the replica feeding the stream and
-- cleared (ended_*) when its condition ends; acknowledged by an operator (acked_*). Times: *_t
-- on the stream's clock (seconds, the gateway's), *_at on the server's (Unix ms).
CREATE TABLE alerts (
    id           INTEGER PRIMARY KEY AUTOINCREMENT,
    subject_id   INTEGER NOT NULL REFERENCES subjects (id) ON DELETE CASCADE,
    stream_id    TEXT    NOT NULL,
    kind         TEXT    NOT NULL,
    -- The kind, or for a zone alert 'zone:' and the zone id: one open alert per stream and key.
    key          TEXT    NOT NULL,
    detail       TEXT,
    started_t    REAL    NOT NULL,
    started_at   INTEGER NOT NULL,
    ended_t      REAL,
    ended_at     INTEGER,
    x            REAL    NOT NULL,
    y            REAL    NOT NULL,
    z            REAL    NOT NULL,
    acked_by     INTEGER,
    acked_label  TEXT,
    acked_at     INTEGER
);
CREATE INDEX alerts_subject ON alerts (subject_id, id);
CREATE UNIQUE INDEX alerts_open ON alerts (stream_id, key) WHERE ended_at IS NULL;

-- Sites (issue 13, item 3): a plan image with its scale and origin, and the floors (JSON, as
-- core::zones::Floor). The plan's pixel (origin_px, origin_py) is the map frame's origin; a pixel
-- is scale_m metres; image rows grow downwards, the map's Y upwards.
CREATE TABLE sites (
    id           INTEGER PRIMARY KEY AUTOINCREMENT,
    name         TEXT    NOT NULL UNIQUE,
    floors       TEXT    NOT NULL,
    plan_type    TEXT,
    plan         BLOB,
    plan_width   INTEGER,
    plan_height  INTEGER,
    scale_m      REAL  NOT NULL,
    origin_px    REAL  NOT NULL,
    origin_py    REAL  NOT NULL,
    created_at   INTEGER NOT NULL,
    updated_at   INTEGER NOT NULL
);
-- Zones: a polygon (JSON [[x, y], ...], map metres) on one floor of a site (an index into its floors).
CREATE TABLE zones (
    id           INTEGER PRIMARY KEY AUTOINCREMENT,
    site_id      INTEGER NOT NULL REFERENCES sites (id) ON DELETE CASCADE,
    name         TEXT    NOT NULL,
    floor        INTEGER NOT NULL,
    polygon      TEXT    NOT NULL,
    created_at   INTEGER NOT NULL
);
CREATE INDEX zones_site ON zones (site_id, id);
