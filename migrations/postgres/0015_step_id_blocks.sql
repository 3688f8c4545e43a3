-- Ingest that scales with replicas (src/store/commit/postgres.rs).
--
-- Step ids in blocks: each group commit reserves the ids of its rows with one short statement
-- of its own (`UPDATE step_ids … RETURNING`), after it has taken the advisory locks of the runs
-- it writes, and copies its rows with those ids. So a group's rows have consecutive ids, a
-- run's ids are committed in order, and groups of different runs commit side by side: no lock
-- is held across every replica's commits. The identity sequence of `steps.id` is no longer
-- drawn from.
CREATE TABLE step_ids (
    only_row BOOLEAN PRIMARY KEY DEFAULT true CHECK (only_row),
    next_id  BIGINT  NOT NULL
);
INSERT INTO step_ids (next_id) SELECT COALESCE(MAX(id), 0) + 1 FROM steps;

-- The rows a group commit writes per step carry no foreign keys: checking them was four
-- fifths of PostgreSQL's work per inserted step (a lookup in `runs` and one in `sessions` for
-- every row). The commit keeps what they guarded: it writes a batch only for a session whose
-- cursor it read in the same transaction, under the run's advisory lock, which deleting a run
-- takes too, and a session belongs to a run that exists (`sessions` keeps its key). Label
-- requests are written in the same transaction as their steps, and deleted with them.
ALTER TABLE steps DROP CONSTRAINT IF EXISTS steps_run_key_fkey;
ALTER TABLE steps DROP CONSTRAINT IF EXISTS steps_session_key_fkey;
ALTER TABLE label_requests DROP CONSTRAINT IF EXISTS label_requests_step_id_fkey;
ALTER TABLE label_requests DROP CONSTRAINT IF EXISTS label_requests_run_key_fkey;
