-- Exact quotas (docs/algorithms.md, "Exact budgets"): the group commit cuts each iteration at its
-- quota. A step that arrives once its iteration has what the quota asks (in flight when it was
-- met, or from another worker) is kept as surplus: stored, marked, outside D, with no label
-- request. The label a worker sent with it is kept in `surplus_label`, not `expert_label`, so
-- every read of D (`expert_label IS NOT NULL`) leaves it out. Under an episode quota an episode
-- joins D only whole: one still under way when its iteration closes, or one its session leaves
-- unfinished, is set aside as surplus then.
ALTER TABLE steps ADD COLUMN surplus INTEGER NOT NULL DEFAULT 0;
ALTER TABLE steps ADD COLUMN surplus_label BLOB;

ALTER TABLE iteration_stats ADD COLUMN surplus INTEGER NOT NULL DEFAULT 0;           -- steps kept as surplus
ALTER TABLE iteration_stats ADD COLUMN episodes_started INTEGER NOT NULL DEFAULT 0;  -- episode quotas: episodes begun
ALTER TABLE iteration_stats ADD COLUMN episodes_ended INTEGER NOT NULL DEFAULT 0;    -- ... and ended (done or set aside)
ALTER TABLE iteration_stats ADD COLUMN closed INTEGER NOT NULL DEFAULT 0;            -- 1 once an episode quota is met

-- Under an episode quota, each session's episode under way: where its rows start (to set them
-- aside) and how many of its steps count toward the step quota. No foreign keys: a row goes
-- with its episode (and with its run, in `Store::delete_run`).
CREATE TABLE open_episodes (
    session_key   INTEGER PRIMARY KEY,
    run_key       INTEGER NOT NULL,
    iteration     INTEGER NOT NULL,
    episode       INTEGER NOT NULL,
    first_step_id INTEGER NOT NULL,
    counted       INTEGER NOT NULL
);

CREATE INDEX open_episodes_by_iteration ON open_episodes(run_key, iteration);
