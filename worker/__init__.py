"""Celery worker: tasks, job records, progress events, object storage. Arrives with the service issue."""
