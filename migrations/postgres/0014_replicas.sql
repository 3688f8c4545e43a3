-- The replicas alive now: each upserts its row by heartbeat (`service::leases`), and a row not
-- renewed before `expires_at` is a replica gone. The count of live rows is R in each replica's
-- fair share of trainer leases, ⌈N / R⌉ of the N unfinished runs.
CREATE TABLE replicas (
    id         TEXT        PRIMARY KEY,
    expires_at TIMESTAMPTZ NOT NULL
);
