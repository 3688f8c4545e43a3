-- PostgreSQL's step id blocks and the foreign keys it dropped from `steps` and
-- `label_requests` (migrations/postgres/0015_step_id_blocks.sql) have no counterpart here:
-- SQLite's one writer assigns a group's rowids in commit order, consecutive, and does not
-- check foreign keys. This file keeps the two folders numbered alike.
SELECT 1;
