-- A run's lifecycle, as migrations/sqlite/0012_run_lifecycle.sql: runs an admin archived
-- (hidden from the lists unless asked for), and when a worker was last seen on each session (its
-- opening, then every committed batch, written with the session's cursor in the group commit's
-- transaction). A run's last_worker_seen_ms is the newest of its sessions'. A cancelled run is
-- status 'cancelled', which needs no change here.
ALTER TABLE runs ADD COLUMN archived BOOLEAN NOT NULL DEFAULT false;
ALTER TABLE sessions ADD COLUMN last_seen_ms BIGINT;
-- A run's sessions: its last worker seen, and deleting a run with every row keyed by it.
CREATE INDEX sessions_by_run ON sessions(run_key);
