-- The labeling queue: every step stored without an expert label gets a request here, in the
-- same transaction as the step. A request is leased to one labeler at a time for a time to
-- live; a lease that has expired counts as no lease at all, so its requests return to the
-- queue by themselves, with no sweeper to run.

CREATE TABLE label_requests (
    step_id             INTEGER PRIMARY KEY REFERENCES steps(id),
    run_key             INTEGER NOT NULL REFERENCES runs(key),
    iteration           INTEGER NOT NULL,
    created_at_ms       INTEGER NOT NULL,
    -- How unsure the learner was (1 - margin between its two likeliest actions); NULL when the
    -- learner cannot say. Orders the queue "most uncertain first".
    uncertainty         REAL,
    -- pending | leased | labeled | skipped
    state               TEXT    NOT NULL DEFAULT 'pending',
    lease_id            TEXT,
    leased_by           TEXT,
    lease_expires_at_ms INTEGER
);

CREATE INDEX label_requests_queue ON label_requests(run_key, state, step_id);

-- Every label given over the API, oldest first. An override adds a row and keeps the old one;
-- `previous_label` is what the step held before, so the trainer can take it back out of its
-- sufficient statistics.
CREATE TABLE labels (
    id             INTEGER PRIMARY KEY,
    step_id        INTEGER NOT NULL REFERENCES steps(id),
    run_key        INTEGER NOT NULL REFERENCES runs(key),
    labeler        TEXT    NOT NULL,
    lease_id       TEXT,
    given_at_ms    INTEGER NOT NULL,
    label          BLOB    NOT NULL,
    previous_label BLOB,
    learner_action BLOB                -- what the learner proposed in that state
);

CREATE INDEX labels_by_run ON labels(run_key, id);
CREATE INDEX labels_by_step ON labels(step_id);

-- The trainer's cursor into `labels`, next to its cursor into `steps`.
ALTER TABLE fit_state ADD COLUMN through_label_id INTEGER NOT NULL DEFAULT 0;
