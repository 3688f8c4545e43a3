-- Algorithms that aggregate only some of the steps they stream (Forward Training, HG-DAgger,
-- the query-efficient variant) and count the expert's takeovers.
ALTER TABLE steps ADD COLUMN aggregated INTEGER NOT NULL DEFAULT 1;  -- 0: kept for the record, never fit on
ALTER TABLE steps ADD COLUMN takeover INTEGER NOT NULL DEFAULT 0;    -- control passed to the expert here
ALTER TABLE iteration_stats ADD COLUMN aggregated INTEGER NOT NULL DEFAULT 0;  -- steps that belong in D
ALTER TABLE iteration_stats ADD COLUMN takeovers INTEGER NOT NULL DEFAULT 0;
UPDATE iteration_stats SET aggregated = steps;
