"""One lease per running job: who may run it now, and evidence that its worker lives.

`pano3d:job:<id>:lease` holds the holder's token, set only if absent and expiring
after `lease_ttl`; a thread renews it every third of that while the job runs. So
- a second delivery of a job (Celery redelivers after a lost worker process, or
  after its visibility timeout) finds the lease taken and does not run the job a
  second time at once;
- a job whose whole worker died (SIGKILL, out of memory, a lost machine) loses its
  lease within `lease_ttl`, and a sweeper (worker.sweeper) requeues it.
A holder that cannot renew in time (Redis away longer than the lease) finds the
lease gone and marks it lost: its job stops at the next check instead of running
beside the one that replaced it.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading

import redis

from worker.jobs import lease_key

log = logging.getLogger("pano3d.worker")

# Compare-and-renew and compare-and-delete: only the holder may extend or end its lease.
_RENEW = "if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('PEXPIRE', KEYS[1], ARGV[2]) end return 0"
_RELEASE = "if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end return 0"


def holder_name(role: str = "worker") -> str:
    """`<role>@<host>:<pid>`: who holds a lease, for logs and for people reading Redis."""
    return f"{role}@{socket.gethostname()}:{os.getpid()}"


class Lease:
    def __init__(self, client: redis.Redis, job_id: str, ttl: float, holder: str):
        self.r = client
        self.job_id = job_id
        self.key = lease_key(job_id)
        self.ttl_ms = int(ttl * 1000)
        self.token = f"{holder}:{secrets.token_hex(4)}"
        self.lost = threading.Event()
        self._renew = client.register_script(_RENEW)
        self._release = client.register_script(_RELEASE)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def acquire(self) -> bool:
        """Take the lease (and start renewing it); False when someone else holds it."""
        if not self.r.set(self.key, self.token, nx=True, px=self.ttl_ms):
            return False
        self._thread = threading.Thread(target=self._keep, name=f"pano3d-lease-{self.job_id}", daemon=True)
        self._thread.start()
        return True

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        try:
            self._release(keys=[self.key], args=[self.token])
        except redis.RedisError as exc:  # it expires by itself
            log.warning("releasing the lease of job %s failed: %s", self.job_id, exc)

    def _keep(self) -> None:
        while not self._stop.wait(self.ttl_ms / 3000):
            try:
                renewed = self._renew(keys=[self.key], args=[self.token, self.ttl_ms])
            except redis.RedisError as exc:  # try again: the lease may still be alive when Redis answers
                log.warning("renewing the lease of job %s failed: %s", self.job_id, exc)
                continue
            if not renewed:
                log.error("job %s lost its lease (not renewed within %d ms); stopping it", self.job_id, self.ttl_ms)
                self.lost.set()
                return
