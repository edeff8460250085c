"""The worker's Celery app: `celery -A worker.celery_app worker -Q cpu,gpu`.

Settings come from the PANO3D_* environment (worker.settings); the task and the
process lifecycle hooks are in worker.tasks and worker.lifecycle.
"""

from worker.queue import make_celery
from worker.settings import Settings

app = make_celery(Settings.from_env())
app.conf.include = ["worker.lifecycle", "worker.tasks"]
