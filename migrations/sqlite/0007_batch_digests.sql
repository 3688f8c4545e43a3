-- A digest of every batch a session committed (domain::step::BatchDigest): a resend of a
-- committed sequence is acked as a duplicate only when it carries the same steps. Batches
-- committed before this table existed have no digest; their resends are acked unchecked.
CREATE TABLE batch_digests (
    session_key INTEGER NOT NULL REFERENCES sessions(key),
    sequence    INTEGER NOT NULL,
    digest      BLOB    NOT NULL,
    PRIMARY KEY (session_key, sequence)
) WITHOUT ROWID;
