"""Child processes that cannot outlive their parent, and stopping them in steps."""

from __future__ import annotations

import ctypes
import signal
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

_PR_SET_PDEATHSIG = 1


# Looked up here, not in the child: between fork and exec a child of a threaded parent
# must not take locks another thread may have held at the fork (dlopen's among them).
_prctl = ctypes.CDLL(None, use_errno=True).prctl if sys.platform.startswith("linux") else None


def _die_with_parent() -> None:  # runs in the child between fork and exec
    # Linux only: the kernel sends SIGTERM to the child when its parent dies, even by
    # SIGKILL, so `pano3d serve` never leaves an orphaned Redis or worker behind. The
    # "parent" is the thread that started the child: that thread must outlive it.
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def spawn(args: Sequence[str], **kwargs: Any) -> subprocess.Popen[bytes]:
    """Start a child in its own session (a terminal's Ctrl-C reaches only the parent,
    which then stops the children in order) that dies with its parent on Linux."""
    preexec = _die_with_parent if sys.platform.startswith("linux") else None
    return subprocess.Popen(list(args), start_new_session=True, preexec_fn=preexec, **kwargs)


def worker_command(concurrency: int, name: str, log_level: str = "warning") -> list[str]:
    """The command line of a Celery worker process of this project: both queues,
    `concurrency` job processes taking one job at a time, node `name` (`%h` is the host),
    no gossip or mingle (the workers share nothing but Redis)."""
    return [
        sys.executable,
        "-m",
        "celery",
        "-A",
        "worker.celery_app",
        "worker",
        "-Q",
        "cpu,gpu",
        "-c",
        str(concurrency),
        "--prefetch-multiplier",
        "1",
        "-n",
        name,
        "--without-gossip",
        "--without-mingle",
        "-l",
        log_level.upper(),
    ]


def stop(proc: subprocess.Popen[bytes], steps: Sequence[tuple[int, float]]) -> int | None:
    """Send each (signal, seconds to wait) in turn until the process has exited, then
    SIGKILL; returns its exit code."""
    for sig, wait in steps:
        if proc.poll() is not None:
            break
        try:
            proc.send_signal(sig)
            proc.wait(wait)
        except subprocess.TimeoutExpired:
            continue
        except ProcessLookupError:
            break
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    return proc.returncode
