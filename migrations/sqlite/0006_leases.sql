-- Every lease the labeling queue handed out with at least one request in it: a label
-- submission must name one of these, held by its labeler (or come from an admin without a
-- lease). The requests' own lease columns say who holds them now; this table remembers that a
-- lease was given, also after its requests expire into someone else's lease.
CREATE TABLE leases (
    lease_id      TEXT    PRIMARY KEY,
    run_key       INTEGER NOT NULL REFERENCES runs(key),
    labeler       TEXT    NOT NULL,
    created_at_ms INTEGER NOT NULL,
    expires_at_ms INTEGER NOT NULL
);

-- The leases named by the queue before this table existed.
INSERT OR IGNORE INTO leases (lease_id, run_key, labeler, created_at_ms, expires_at_ms)
SELECT lease_id, run_key, MIN(leased_by), 0, COALESCE(MAX(lease_expires_at_ms), 0)
FROM label_requests
WHERE lease_id IS NOT NULL AND leased_by IS NOT NULL
GROUP BY lease_id, run_key;
