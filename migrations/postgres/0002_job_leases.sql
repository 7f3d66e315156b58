-- Job leases (as migrations/sqlite/0006_job_leases.sql): the replica that claimed a job
-- (lease_owner) runs it while it renews lease_until (Unix ms); a job whose lease ran out is
-- claimed again by another replica (FOR UPDATE SKIP LOCKED, so by exactly one).
ALTER TABLE jobs ADD COLUMN lease_owner TEXT;
ALTER TABLE jobs ADD COLUMN lease_until BIGINT;
