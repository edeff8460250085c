"""Keeping `pano3d serve`'s children alive: a dead worker or embedded Redis is started
again, with backoff, while the API keeps serving.

Each child is polled twice a second. One that exited is logged, its leftover
processes are killed (a Celery worker's pool processes share its process group and
would run on unsupervised), and it is started again after 1 s, then 2, 4, ... up to
30 s while it keeps dying; a child that has run for a minute starts over at 1 s.
`status()` is what `/readyz` shows: each child's restarts, and not ready while one is down.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from pipeline.errors import Pano3DError

log = logging.getLogger("pano3d.serve")
#: Backoff between restarts of a child that keeps dying (seconds), and how long one must
#: run to count as started well again.
FIRST_DELAY, MAX_DELAY, STABLE_AFTER = 1.0, 30.0, 60.0
POLL = 0.5


@dataclass
class Child:
    """A supervised process: `start()` launches it, `cleanup(proc)` runs after it died."""

    name: str
    start: Callable[[], subprocess.Popen[bytes]]
    proc: subprocess.Popen[bytes] | None = None
    cleanup: Callable[[subprocess.Popen[bytes]], None] | None = None
    restarts: int = 0
    last_exit: str | None = None
    delay: float = FIRST_DELAY
    started_at: float = field(default_factory=time.monotonic)
    restart_at: float | None = None  # set while it is down: when the next start is due

    def describe(self) -> tuple[bool, str]:
        if self.restart_at is not None:
            wait = max(0.0, self.restart_at - time.monotonic())
            return False, f"down ({self.last_exit}); restart {self.restarts + 1} in {wait:.0f} s"
        if not self.restarts:
            return True, "running"
        return True, f"running; restarted {self.restarts} time{'s' * (self.restarts > 1)} (last: {self.last_exit})"


def kill_group(proc: subprocess.Popen[bytes]) -> None:
    """SIGKILL what is left of a dead child's process group (it was started in a session
    of its own, so its group id is its pid, which stays unused while members remain)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


class Supervisor:
    """Keeps `children` alive; `publish(status())` after every poll, when given (the status
    for API processes other than this one)."""

    def __init__(self, children: list[Child], publish: Callable[[dict[str, tuple[bool, str]]], None] | None = None):
        self.children = children
        self.publish = publish
        self._lock = threading.Lock()  # a restart and the final stop never overlap
        self._stopping = threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="pano3d-supervisor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """No more restarts (one under way finishes first); the caller then stops the
        children, and calls `close`."""
        with self._lock:
            self._stopping.set()

    def close(self) -> None:
        self._closed.set()
        if self._thread.ident is not None:  # started (a start-up error may come first)
            self._thread.join(timeout=5)

    def status(self) -> dict[str, tuple[bool, str]]:
        return {c.name: c.describe() for c in self.children}

    def _loop(self) -> None:
        while not self._stopping.wait(POLL):
            for child in self.children:
                with self._lock:
                    if self._stopping.is_set():
                        break
                    self._check(child)
            if self.publish is not None:
                self.publish(self.status())
        # The children this thread started die when it ends (PR_SET_PDEATHSIG follows the
        # thread that forked, worker.processes): it must outlive their orderly stop.
        self._closed.wait()

    def _check(self, child: Child) -> None:
        now = time.monotonic()
        if child.restart_at is None:
            if child.proc is None or child.proc.poll() is None:
                if now - child.started_at > STABLE_AFTER:
                    child.delay = FIRST_DELAY
                return
            code = child.proc.returncode
            child.last_exit = _exit_text(code)
            if child.cleanup is not None:
                child.cleanup(child.proc)
            child.restart_at = now + child.delay
            log.error(
                "%s %s; starting it again in %g s (restart %d)",
                child.name,
                child.last_exit,
                child.delay,
                child.restarts + 1,
            )
            return
        if now < child.restart_at:
            return
        try:
            child.proc = child.start()
        except (Pano3DError, OSError) as exc:  # it stays down; the next try waits longer
            child.last_exit = f"failed to start: {exc}"
            child.delay = min(child.delay * 2, MAX_DELAY)
            child.restart_at = now + child.delay
            log.error("%s %s; trying again in %g s", child.name, child.last_exit, child.delay)
            return
        child.restarts += 1
        child.started_at = time.monotonic()
        child.restart_at = None
        child.delay = min(child.delay * 2, MAX_DELAY)
        log.warning("%s started again (restart %d, pid %d)", child.name, child.restarts, child.proc.pid)


def _exit_text(code: int) -> str:
    if code >= 0:
        return f"exited with code {code}"
    try:
        return f"killed by {signal.Signals(-code).name}"
    except ValueError:
        return f"killed by signal {-code}"
