"""The worker's Celery app: `celery -A worker.celery_app worker -Q cpu,gpu`.

Settings come from the PANO3D_* environment (service.settings); the task and the
process lifecycle hooks are in worker.tasks and worker.lifecycle.
"""

from service.settings import Settings
from worker.queue import make_celery

app = make_celery(Settings.from_env())
app.conf.include = ["worker.lifecycle", "worker.tasks"]
