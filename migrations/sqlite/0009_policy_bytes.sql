-- Policy versions stored compactly (src/store/policy_bytes.rs): each version's weights as a
-- binary body, and every random Fourier map once per run in `feature_maps`, named by key from
-- the versions that use it, instead of once per version and ensemble member inside its JSON.
--
-- The versions written before this migration keep their JSON, moved to `policy_json`, and are
-- read from it; every version written since fills `policy` instead. A row holds exactly one of
-- the two. `policies` was WITHOUT ROWID; rows of many kilobytes belong in a rowid table, so it
-- is rebuilt as one (SQLite cannot change a column's NOT NULL in place either).

CREATE TABLE feature_maps (
    key       INTEGER PRIMARY KEY,
    run_key   INTEGER NOT NULL REFERENCES runs(key),
    digest    BLOB    NOT NULL,             -- SHA-256 of (n, s, Ω, b): the same map is stored once
    input_dim INTEGER NOT NULL,             -- n
    features  INTEGER NOT NULL,             -- D
    scale     REAL    NOT NULL,             -- s
    omega     BLOB    NOT NULL,             -- Ω: D × n little-endian f64, row-major
    phase     BLOB    NOT NULL,             -- b: D little-endian f64
    UNIQUE (run_key, digest)
);

CREATE TABLE policies_compact (
    run_key                 INTEGER NOT NULL REFERENCES runs(key),
    version                 INTEGER NOT NULL,
    created_at_ms           INTEGER NOT NULL,
    trained_after_iteration INTEGER NOT NULL,     -- 0 for the initial policy
    beta                    REAL    NOT NULL,     -- beta of the iteration whose fit this is
    dataset_size            INTEGER NOT NULL,
    fit_seconds             REAL    NOT NULL,
    policy                  BLOB,                 -- the binary form; NULL in older rows
    policy_json             TEXT,                 -- the Policy as JSON, older rows only
    evaluation              TEXT,                 -- Evaluation as JSON, NULL when not scored
    PRIMARY KEY (run_key, version),
    CHECK ((policy IS NULL) <> (policy_json IS NULL))
);

INSERT INTO policies_compact (run_key, version, created_at_ms, trained_after_iteration, beta,
                              dataset_size, fit_seconds, policy, policy_json, evaluation)
SELECT run_key, version, created_at_ms, trained_after_iteration, beta,
       dataset_size, fit_seconds, NULL, policy, evaluation
FROM policies;

DROP TABLE policies;
ALTER TABLE policies_compact RENAME TO policies;
