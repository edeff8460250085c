"""The service core that the HTTP API (`api`) and the Celery worker (`worker`) share:
settings (`settings`), job records (`schemas`) and their store in Redis (`jobs`), and
object storage (`storage`). It imports neither of them. See docs/service.md."""
