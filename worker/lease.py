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

The lease names its holder's process (pid, machine boot and pid namespace), so a
delivery or a sweeper on the same machine that finds a lease whose holder process no
longer exists (a pool process killed mid-job) takes it over at once instead of waiting
up to `lease_ttl` for it to lapse. A holder elsewhere is never judged dead this way.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
from functools import cache
from pathlib import Path

import redis

from service.jobs import lease_key, text

log = logging.getLogger("pano3d.worker")

# Compare-and-renew and compare-and-delete: only the holder may extend or end its lease.
_RENEW = "if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('PEXPIRE', KEYS[1], ARGV[2]) end return 0"
_RELEASE = "if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end return 0"


def holder_name(role: str = "worker") -> str:
    """`<role>@<host>:<pid>`: who holds a lease, for logs and for people reading Redis."""
    return f"{role}@{socket.gethostname()}:{os.getpid()}"


@cache
def _machine() -> str:
    """Where a pid means one process: this boot of this machine, this pid namespace."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        return f"{boot}/{os.stat('/proc/self/ns/pid').st_ino}"
    except OSError:  # not Linux: no takeover (the lease lapses by itself)
        return ""


def _process_gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return True
    except (OSError, IndexError):
        return False
    return state in ("Z", "X")  # a zombie runs nothing any more


def holder_is_gone(token: str) -> bool:
    """True when `token` (a Lease's) names a process of this machine that no longer runs."""
    parts = token.split("|")
    if len(parts) != 4 or not parts[1] or parts[1] != _machine() or not parts[2].isdigit():
        return False
    pid = int(parts[2])
    return pid != os.getpid() and _process_gone(pid)


class Lease:
    def __init__(self, client: redis.Redis, job_id: str, ttl: float, holder: str):
        self.r = client
        self.job_id = job_id
        self.key = lease_key(job_id)
        self.ttl_ms = int(ttl * 1000)
        self.token = f"{holder}|{_machine()}|{os.getpid()}|{secrets.token_hex(4)}"
        self.lost = threading.Event()
        self.took_over = False  # acquired from a holder process that was gone
        self._renew = client.register_script(_RENEW)
        self._release = client.register_script(_RELEASE)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def acquire(self) -> bool:
        """Take the lease (and start renewing it); False when someone else holds it."""
        if not self.r.set(self.key, self.token, nx=True, px=self.ttl_ms):
            held = self.r.get(self.key)
            if held is None or not holder_is_gone(text(held)):
                return False
            # Compare-and-delete: only that dead holder's lease goes, then it is taken as usual.
            if not self._release(keys=[self.key], args=[held]) or not self.r.set(
                self.key, self.token, nx=True, px=self.ttl_ms
            ):
                return False
            log.warning(
                "job %s: its lease holder %s no longer runs; taking the job over",
                self.job_id,
                text(held).split("|")[0],
            )
            self.took_over = True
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
