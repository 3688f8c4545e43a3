-- People taking over live workers (HG-DAgger with a person for its gate; `service::live`).
-- A row per takeover segment: who held which worker's session, from when to when, and the
-- first and last step the person drove (episode, t), filled in as the driven steps commit.
-- The steps themselves carry the person's action as `expert_label`; a step belongs to the
-- segment of its session whose range holds its (episode, t).
CREATE TABLE takeovers (
    id            INTEGER PRIMARY KEY,
    run_key       INTEGER NOT NULL,
    session_id    TEXT    NOT NULL,
    worker        TEXT    NOT NULL,
    labeler       TEXT    NOT NULL,
    started_at_ms INTEGER NOT NULL,
    ended_at_ms   INTEGER,                 -- NULL while the person holds the worker
    end_reason    TEXT,
    first_episode INTEGER,                 -- NULL until a driven step commits
    first_t       INTEGER,
    last_episode  INTEGER,
    last_t        INTEGER,
    steps         INTEGER NOT NULL DEFAULT 0,
    reward        REAL    NOT NULL DEFAULT 0, -- the driven steps' rewards, summed
    help_wait_ms  INTEGER                  -- how long the worker had asked for help, if it had
);
CREATE INDEX takeovers_by_run ON takeovers(run_key, id);

-- The fleet's reward per run, summed over every live step committed: the numerator of
-- Fleet-DAgger's return on human effort.
CREATE TABLE live_totals (
    run_key INTEGER PRIMARY KEY,
    steps   INTEGER NOT NULL DEFAULT 0,
    reward  REAL    NOT NULL DEFAULT 0
);
