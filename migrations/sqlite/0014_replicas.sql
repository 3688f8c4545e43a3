-- The replicas alive now (see migrations/postgres/0014_replicas.sql). SQLite has one server,
-- which holds every trainer lease and never writes here: the table keeps both schemas alike.
CREATE TABLE replicas (
    id         TEXT    PRIMARY KEY,
    expires_at INTEGER NOT NULL
);
