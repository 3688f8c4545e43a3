-- Why a run failed (status 'failed'): its fits panicked too many times in a row. NULL for
-- every other run, and for every run written before the status existed.
ALTER TABLE runs ADD COLUMN failed_reason TEXT;
