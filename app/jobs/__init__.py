"""Bulk enrollment: `bulk_enrollment.BulkEnrollment` is the service the routes call; `staging`
writes a job's photos and commits it, `worker` enrolls them, `callbacks` reports a job's end."""
