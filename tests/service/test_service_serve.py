"""`pano3d serve` from a clean data directory: embedded Redis, worker, API; clean exit."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from service_helpers import REPO, service_env, wait_ready

from worker.redis_server import free_port


def descendants(pid: int) -> set[int]:
    """Every process below `pid` (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(entry.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process tree from /proc")
@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_serve_starts_clean_and_stops_without_leftovers(tmp_path, stop_signal):
    data = tmp_path / "data"
    port = free_port()
    env = service_env()
    log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            str(data),
            "--log-level",
            "warning",
        ],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        wait_ready(f"http://127.0.0.1:{port}", proc)
        family = descendants(proc.pid)
        assert len(family) >= 3  # redis-server, the celery main process and its pool child
        assert (data / "redis").is_dir() and (data / "storage").is_dir()
        proc.send_signal(stop_signal)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    leftovers = {p for p in family if alive(p)}
    assert not leftovers, (tmp_path / "serve.log").read_text()[-2000:]


def api_processes(pid: int) -> set[int]:
    """The processes below `pid` that multiprocessing spawned (uvicorn's API processes)."""
    found = set()
    for p in descendants(pid):
        try:
            if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes() and alive(p):
                found.add(p)
        except OSError:
            pass
    return found


def connections_held(pids: set[int], port: int) -> dict[int, int]:
    """How many established TCP connections to local `port` each of `pids` holds (Linux /proc)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if int(fields[1].rsplit(":", 1)[1], 16) == port and fields[3] == "01":
                inodes.add(fields[9])
    held = {}
    for pid in pids:
        links = [os.readlink(f) for f in Path(f"/proc/{pid}/fd").iterdir() if f.is_symlink()]
        held[pid] = sum(link.startswith("socket:[") and link[8:-1] in inodes for link in links)
    return held


def keep_alive_clients(port: int, n: int) -> list[socket.socket]:
    """`n` connections opened at once (one after another, as fast as the kernel completes
    them), then each answered once and left open."""
    clients = [socket.create_connection(("127.0.0.1", port), timeout=10) for _ in range(n)]
    for c in clients:
        c.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    for c in clients:
        assert c.recv(65536).startswith(b"HTTP/1.1 200")
    return clients


def wait_serving(port: int, api: set[int], timeout: float = 60.0) -> None:
    """Until each of the API processes `api` has taken one of our connections."""
    seen: set[int] = set()
    deadline = time.monotonic() + timeout
    while seen != api and time.monotonic() < deadline:
        (c,) = keep_alive_clients(port, 1)
        seen |= {p for p, n in connections_held(api, port).items() if n}
        c.close()
        time.sleep(0.1)
    assert seen == api, f"API processes {api - seen} took no connection in {timeout} s"


def assert_shared_evenly(port: int, api: set[int]) -> None:
    """Keep-alive clients connecting at once are shared evenly by the API processes: one
    process taking most of them would make each of its clients wait behind the others
    (api.accept; asyncio's own accepting gave 39 / 1)."""
    clients = keep_alive_clients(port, 40)
    held = connections_held(api, port)
    for c in clients:
        c.close()
    assert sum(held.values()) == 40 and min(held.values()) >= 10, held


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process tree from /proc")
def test_serve_with_two_api_processes_keeps_both_and_stops_clean(tmp_path):
    data = tmp_path / "data"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    log = open(tmp_path / "serve.log", "wb")
    command = [sys.executable, "-m", "pipeline.cli", "serve", "--port", str(port), "--data-dir", str(data)]
    proc = subprocess.Popen(
        [*command, "--api-workers", "2", "--log-level", "warning"],
        cwd=REPO,
        env=service_env(),
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    family: set[int] = set()
    try:
        wait_ready(base, proc)
        first = api_processes(proc.pid)
        family = descendants(proc.pid)
        assert len(first) == 2
        for _ in range(10):  # fresh connections, spread over both; each sees the supervised worker
            checks = httpx.get(base + "/readyz", timeout=5).json()["checks"]
            assert checks["supervised_worker"].startswith("running")
        assert_shared_evenly(port, first)
        os.kill(min(first), signal.SIGKILL)
        assert httpx.get(base + "/healthz", timeout=5).status_code == 200  # the other one answers
        deadline = time.monotonic() + 60
        while len(api_processes(proc.pid) - {min(first)}) < 2 and time.monotonic() < deadline:
            time.sleep(0.5)
        now = api_processes(proc.pid) - {min(first)}
        assert len(now) == 2  # uvicorn started a new one
        wait_serving(port, now - first)
        assert_shared_evenly(port, now)  # the new one took the dead one's place on the board
        family = descendants(proc.pid)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:  # a failed assertion: stop it all, leaving nothing running
            family |= descendants(proc.pid)
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
            for p in family:
                if alive(p):
                    os.kill(p, signal.SIGKILL)
        log.close()
    assert not {p for p in family if alive(p)}, (tmp_path / "serve.log").read_text()[-2000:]
    assert not (data / "api-connections.bin").exists()
    assert not (data / "serve-status.json").exists()
