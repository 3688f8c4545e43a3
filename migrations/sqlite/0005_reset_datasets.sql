-- GUITAR, FILTER and MM: expert and offline datasets uploaded to a run, and the versions of
-- its learned reward.
CREATE TABLE datasets (
    key           INTEGER PRIMARY KEY,
    run_key       INTEGER NOT NULL REFERENCES runs(key),
    name          TEXT    NOT NULL,
    kind          TEXT    NOT NULL,              -- 'expert' or 'offline'
    transitions   INTEGER NOT NULL,
    episodes      INTEGER NOT NULL,
    created_at_ms INTEGER NOT NULL,
    UNIQUE (run_key, name)
);

CREATE TABLE dataset_rows (
    id              INTEGER PRIMARY KEY,
    dataset_key     INTEGER NOT NULL REFERENCES datasets(key) ON DELETE CASCADE,
    episode         INTEGER NOT NULL,
    t               INTEGER NOT NULL,
    observation     BLOB    NOT NULL,
    action          BLOB    NOT NULL,
    simulator_state BLOB
);

CREATE INDEX dataset_rows_by_dataset ON dataset_rows(dataset_key);

CREATE TABLE discriminators (
    run_key       INTEGER NOT NULL REFERENCES runs(key),
    version       INTEGER NOT NULL,
    iteration     INTEGER NOT NULL,
    state         TEXT    NOT NULL,              -- the reward player as JSON
    report        TEXT    NOT NULL,              -- what the step measured, as JSON
    created_at_ms INTEGER NOT NULL,
    PRIMARY KEY (run_key, version)
);
