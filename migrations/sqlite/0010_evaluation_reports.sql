-- Evaluation episodes that workers report for a policy version (Rollouts.ReportEvaluation):
-- the learner alone (beta = 0) in the worker's own simulator. A version's episodes are named
-- by their seed, so a resent report (a worker that reconnected, or another worker with the
-- same seeds) finds its episode stored and stores it no second time. At most the run's
-- evaluation_episodes rows are stored per version: the first that arrived. The version's
-- summary (means of the return, the steps and each metric) is kept in policies.evaluation,
-- written in the same transaction as the rows.

CREATE TABLE evaluation_episodes (
    run_key        INTEGER NOT NULL REFERENCES runs(key),
    version        INTEGER NOT NULL,
    seed           INTEGER NOT NULL,   -- the u64 seed's bits as a signed 64-bit integer
    session_key    INTEGER NOT NULL REFERENCES sessions(key),
    total_return   REAL    NOT NULL,
    steps          INTEGER NOT NULL,
    metrics        TEXT    NOT NULL,   -- {"name": value, ...} as JSON
    reported_at_ms INTEGER NOT NULL,
    PRIMARY KEY (run_key, version, seed)
) WITHOUT ROWID;
