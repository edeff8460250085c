"""Helpers of the service tests: the example scene as form files, reading events."""

from __future__ import annotations

import io
import json
import os
import stat
import subprocess
import time
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

from api.client import SseEvent, iter_sse

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "bedroom"
#: Pipeline options that keep a job to a few seconds on a CPU: no previews, small crops,
#: the default aligner with a short search (4 yaws, 4 steps: about half the time of ICP's
#: eight full starts) and no refinement.
FAST = {
    "crops": {"size": 128},
    "export": {"previews": False, "max_object_gaussians": 1000},
    "align": {"iterations": 4, "yaws": 4},
    "refine": {"backend": "none"},
}
READY_TIMEOUT = 120.0


def service_env() -> dict[str, str]:
    """This process's environment without service settings (PANO3D_*), except the one
    that lets `pano3d serve` start as root, as these tests do in CI."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PANO3D_")}
    return env | {"PANO3D_ALLOW_ROOT": "1"}


@contextmanager
def models_server(root: Path, models: Path) -> Iterator[httpx.Client]:
    """A client of `pano3d serve` (embedded Redis, one worker) in `root` whose
    $PANO3D_MODELS_DIR is `models`; the server stops on exit."""
    import sys

    from pipeline.registry import MODELS_DIR_ENV
    from worker.redis_server import free_port

    port = free_port()
    log = open(root / "serve.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "serve", "--port", str(port), "--data-dir", str(root / "data")]
        + ["--log-level", "warning"],
        cwd=REPO,
        env=service_env() | {MODELS_DIR_ENV: str(models)},
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, proc)
        with httpx.Client(base_url=base, timeout=httpx.Timeout(30.0, read=60.0)) as c:
            yield c
    finally:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def example_files(masks: bool = True) -> list[tuple[str, tuple[str, bytes]]]:
    files = [
        ("panorama", ("pano.png", (EXAMPLE / "panoramas" / "pano.png").read_bytes())),
        ("depth", ("pano.png", (EXAMPLE / "depth" / "pano.png").read_bytes())),
    ]
    if masks:
        files += [("masks", (m.name, m.read_bytes())) for m in sorted((EXAMPLE / "masks" / "pano").glob("*.png"))]
    return files


def events(
    client: httpx.Client,
    job_id: str,
    last_event_id: str | None = None,
    limit: int | None = None,
    timeout: float = 120.0,
) -> list[SseEvent]:
    """The job's events from the start (or after last_event_id) until `done`, or the
    first `limit` of them."""
    headers = {"Last-Event-ID": last_event_id} if last_event_id else {}
    got: list[SseEvent] = []
    with client.stream(
        "GET", f"/v1/jobs/{job_id}/events", headers=headers, timeout=httpx.Timeout(10.0, read=timeout)
    ) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"].startswith("text/event-stream")
        assert r.headers["x-accel-buffering"] == "no"  # proxies must pass events on at once
        for e in iter_sse(r.iter_lines()):
            got.append(e)
            if e.event == "done" or (limit is not None and len(got) >= limit):
                break
    return got


def wait_job(client: httpx.Client, job_id: str) -> dict:
    done = events(client, job_id)[-1]
    assert done.event == "done"
    return json.loads(done.data)


def wait_ready(base_url: str, proc: subprocess.Popen, timeout: float = READY_TIMEOUT) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the service exited with {proc.returncode} before it was ready")
        try:
            if httpx.get(base_url + "/readyz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"the service at {base_url} was not ready after {timeout} s")


def scene_zip(members: dict[str, bytes], symlink: str | None = None) -> bytes:
    """A zip of {name: data}, plus a symbolic link member (to /etc/passwd) when asked."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
        if symlink:
            info = zipfile.ZipInfo(symlink)
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
            zf.writestr(info, "/etc/passwd")
    return buf.getvalue()


def assert_error(r: httpx.Response, status: int, code: str, *words: str) -> str:
    """The response is the documented JSON error {code, message} with these words; returns the message."""
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"code", "message"} and body["code"] == code, body
    assert "Traceback" not in body["message"]
    for w in words:
        assert w in body["message"], body["message"]
    return body["message"]
