-- Pictures of the states people label (Step.frame): PNG or JPEG bytes, one per step that came
-- with one, beside the label requests and not in `steps`, so the steps' rows stay small. The
-- store keeps the newest `labeling.keep_frames` per run (by step) and deletes older ones as new
-- ones arrive. `session_key`, `episode` and `t` find a frame's episode for the context strip.
CREATE TABLE frames (
    step_id     INTEGER PRIMARY KEY REFERENCES steps(id),
    run_key     INTEGER NOT NULL REFERENCES runs(key),
    session_key INTEGER NOT NULL,
    episode     INTEGER NOT NULL,
    t           INTEGER NOT NULL,
    media_type  TEXT    NOT NULL,
    data        BLOB    NOT NULL
);

CREATE INDEX frames_by_run ON frames(run_key, step_id);
CREATE INDEX frames_by_episode ON frames(run_key, session_key, episode, step_id);
