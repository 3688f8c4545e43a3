-- Exact quotas: the same change as migrations/sqlite/0013_exact_quotas.sql (see there), in
-- PostgreSQL's types. The counters and `open_episodes` are what replicas share: each group
-- commit reads and moves them under the advisory lock that orders every replica's groups.
ALTER TABLE steps ADD COLUMN surplus BOOLEAN NOT NULL DEFAULT false;
ALTER TABLE steps ADD COLUMN surplus_label BYTEA;

ALTER TABLE iteration_stats ADD COLUMN surplus BIGINT NOT NULL DEFAULT 0;
ALTER TABLE iteration_stats ADD COLUMN episodes_started BIGINT NOT NULL DEFAULT 0;
ALTER TABLE iteration_stats ADD COLUMN episodes_ended BIGINT NOT NULL DEFAULT 0;
ALTER TABLE iteration_stats ADD COLUMN closed BOOLEAN NOT NULL DEFAULT false;

CREATE TABLE open_episodes (
    session_key   BIGINT PRIMARY KEY,
    run_key       BIGINT NOT NULL,
    iteration     BIGINT NOT NULL,
    episode       BIGINT NOT NULL,
    first_step_id BIGINT NOT NULL,
    counted       BIGINT NOT NULL
);

CREATE INDEX open_episodes_by_iteration ON open_episodes(run_key, iteration);
