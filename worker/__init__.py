"""Celery worker: the job task, job records and events in Redis, object storage, the
embedded Redis. See docs/service.md."""
