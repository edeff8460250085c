"""Celery worker: the job task, its inputs, outputs, events and lease, the sweeper and
the embedded Redis; the settings, job store and storage it shares with the API are in
`service`. See docs/service.md."""
