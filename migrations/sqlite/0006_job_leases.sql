-- posetrack schema, version 6: job leases (issue 12). A job is run by the process that claimed
-- it (lease_owner, a random id per process start) for as long as it renews its lease
-- (lease_until, Unix ms); a job whose lease ran out is claimed again by any process.
ALTER TABLE jobs ADD COLUMN lease_owner TEXT;
ALTER TABLE jobs ADD COLUMN lease_until INTEGER;
