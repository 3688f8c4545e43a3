-- The aggregated dataset of DAgger and everything around it.
--
-- Runs and sessions have a public text id and an integer key; steps refer to the key so the
-- biggest table stays narrow. Observations and actions are little-endian f32 (or, for discrete
-- actions, one u32) packed into BLOBs: the run's spec says how to read them.

CREATE TABLE runs (
    key            INTEGER PRIMARY KEY,
    id             TEXT    NOT NULL UNIQUE,
    name           TEXT    NOT NULL,
    spec           TEXT    NOT NULL,              -- RunSpec as JSON
    created_at_ms  INTEGER NOT NULL,
    iteration      INTEGER NOT NULL DEFAULT 1,    -- the iteration being collected
    policy_version INTEGER NOT NULL DEFAULT 1,    -- the newest version (= iteration)
    status         TEXT    NOT NULL DEFAULT 'collecting',
    best_version   INTEGER NOT NULL DEFAULT 0
);

CREATE TABLE sessions (
    key            INTEGER PRIMARY KEY,
    id             TEXT    NOT NULL UNIQUE,
    run_key        INTEGER NOT NULL REFERENCES runs(key),
    worker         TEXT    NOT NULL,
    opened_at_ms   INTEGER NOT NULL,
    -- The newest committed batch and step: resends at or below last_sequence are duplicates,
    -- and steps must move forward from (last_episode, last_t).
    last_sequence  INTEGER NOT NULL DEFAULT 0,
    last_episode   INTEGER,
    last_t         INTEGER,
    steps          INTEGER NOT NULL DEFAULT 0
);

CREATE TABLE steps (
    id              INTEGER PRIMARY KEY,
    run_key         INTEGER NOT NULL REFERENCES runs(key),
    session_key     INTEGER NOT NULL REFERENCES sessions(key),
    iteration       INTEGER NOT NULL,             -- = the policy version it acted under
    episode         INTEGER NOT NULL,
    t               INTEGER NOT NULL,
    observation     BLOB    NOT NULL,
    executed_action BLOB    NOT NULL,
    learner_action  BLOB,
    expert_label    BLOB,                         -- NULL: waiting for a label
    reward          REAL    NOT NULL,
    done            INTEGER NOT NULL,
    policy_version  INTEGER NOT NULL,
    beta            REAL    NOT NULL,
    expert_executed INTEGER NOT NULL
);

-- (run_key, id) through the implicit rowid: the trainer reads a run's new steps in order.
CREATE INDEX steps_by_run ON steps(run_key);

-- Counters kept in the same transaction as the steps, so quotas never need a COUNT(*).
CREATE TABLE iteration_stats (
    run_key        INTEGER NOT NULL REFERENCES runs(key),
    iteration      INTEGER NOT NULL,
    steps          INTEGER NOT NULL DEFAULT 0,
    labeled_steps  INTEGER NOT NULL DEFAULT 0,
    episodes       INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (run_key, iteration)
) WITHOUT ROWID;

CREATE TABLE policies (
    run_key                 INTEGER NOT NULL REFERENCES runs(key),
    version                 INTEGER NOT NULL,
    created_at_ms           INTEGER NOT NULL,
    trained_after_iteration INTEGER NOT NULL,     -- 0 for the initial policy
    beta                    REAL    NOT NULL,     -- beta of the iteration whose fit this is
    dataset_size            INTEGER NOT NULL,
    fit_seconds             REAL    NOT NULL,
    policy                  TEXT    NOT NULL,     -- LinearPolicy as JSON
    evaluation              TEXT,                 -- Evaluation as JSON, NULL when not scored
    PRIMARY KEY (run_key, version)
) WITHOUT ROWID;

-- The learner's running state (ridge sufficient statistics) and the last step folded into it,
-- written in the same transaction as the version it produced.
CREATE TABLE fit_state (
    run_key          INTEGER PRIMARY KEY REFERENCES runs(key),
    through_step_id  INTEGER NOT NULL,
    state            BLOB    NOT NULL
);
