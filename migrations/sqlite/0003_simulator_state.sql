-- The simulator's privileged state of a step (little-endian f32), for experts outside the
-- worker: sent with labeling requests to the webhook service and the labeling page.
ALTER TABLE steps ADD COLUMN simulator_state BLOB;
