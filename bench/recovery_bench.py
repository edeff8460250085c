"""Recovery times of `pano3d serve` when one of its processes is SIGKILLed mid-job.

For each victim - `pool` (the Celery pool process running the job), `worker` (the
Celery main process; `pano3d serve` restarts it), `redis` (the embedded Redis;
restarted on its port, data from its append-only file) - a fresh `pano3d serve` in a
temporary folder (its own settings: `--lease-ttl`, default 30 s as shipped) runs the
example room with quick options; when the job's `align` stage starts, the victim gets
SIGKILL. Measured from the kill: `api` - the first 200 of `GET /v1/jobs/{id}` again;
`rerun` - the job `running` again in a new attempt; `done` - the job `succeeded`.

    python bench/recovery_bench.py [--victims pool worker redis] [--lease-ttl 30] [--repeats 1]

Prints a markdown table (and JSON with --json).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from api.client import iter_sse  # noqa: E402
from worker.processes import stop  # noqa: E402
from worker.redis_server import free_port  # noqa: E402

EXAMPLE = REPO / "examples" / "bedroom"
QUICK = {
    "crops": {"size": 128},
    "export": {"previews": False, "max_object_gaussians": 1000},
    "align": {"backend": "icp"},
    "refine": {"backend": "none"},
}


def example_files() -> list[tuple[str, tuple[str, bytes]]]:
    files = [
        ("panorama", ("pano.png", (EXAMPLE / "panoramas" / "pano.png").read_bytes())),
        ("depth", ("pano.png", (EXAMPLE / "depth" / "pano.png").read_bytes())),
    ]
    return files + [("masks", (m.name, m.read_bytes())) for m in sorted((EXAMPLE / "masks" / "pano").glob("*.png"))]


def child(pid: int, program: str) -> int:
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if ppid == pid and program in cmdline:
                return int(entry.name)
    raise RuntimeError(f"process {pid} has no {program} child")


def wait(check, timeout: float, what: str, interval: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"{what} did not happen within {timeout} s")


def one_run(victim: str, lease_ttl: float, folder: Path) -> dict[str, float]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PANO3D_")}
    env |= {"PANO3D_LEASE_TTL": str(lease_ttl), "PANO3D_ALLOW_ROOT": os.environ.get("PANO3D_ALLOW_ROOT", "")}
    log = open(folder / f"serve-{victim}.log", "wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            str(folder / f"data-{victim}"),
            "--log-level",
            "warning",
        ],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, timeout=httpx.Timeout(30.0, read=120.0)) as c:

            def ready() -> bool:
                try:
                    return c.get("/readyz").status_code == 200
                except httpx.TransportError:
                    return False

            wait(ready, 180, "the service ready")
            r = c.post("/v1/jobs", files=example_files(), data={"options": json.dumps(QUICK)})
            r.raise_for_status()
            job_id = r.json()["id"]
            with c.stream("GET", f"/v1/jobs/{job_id}/events") as s:
                for e in iter_sse(s.iter_lines()):
                    data = json.loads(e.data)
                    if e.event == "progress" and (data["stage"], data["status"]) == ("align", "started"):
                        break
            target = child(proc.pid, "redis-server" if victim == "redis" else "celery")
            if victim == "pool":
                target = child(target, "celery")
            os.kill(target, signal.SIGKILL)
            t0 = time.monotonic()
            times: dict[str, float] = {}
            while "done" not in times and time.monotonic() - t0 < 600:
                try:
                    r = c.get(f"/v1/jobs/{job_id}")
                except httpx.TransportError:
                    r = None
                if r is not None and r.status_code == 200:
                    job = r.json()
                    times.setdefault("api", time.monotonic() - t0)
                    if job["attempts"] >= 2 and job["status"] == "running":
                        times.setdefault("rerun", time.monotonic() - t0)
                    if job["status"] in ("succeeded", "failed", "canceled"):
                        if job["status"] != "succeeded":
                            raise RuntimeError(f"the job ended {job['status']}: {job['error']}")
                        times["done"] = time.monotonic() - t0
                        times["attempts"] = job["attempts"]
                time.sleep(0.1)
        return times
    finally:
        stop(proc, [(signal.SIGTERM, 60.0)])
        log.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--victims", nargs="+", default=["pool", "worker", "redis"], choices=["pool", "worker", "redis"])
    ap.add_argument("--lease-ttl", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="pano3d-recovery-") as tmp:
        for victim in args.victims:
            for _ in range(args.repeats):
                rows.append({"victim": victim, **one_run(victim, args.lease_ttl, Path(tmp))})
    print(
        f"lease TTL {args.lease_ttl:g} s; {platform.machine()}, {os.cpu_count()} cores, load average "
        f"{os.getloadavg()[0]:.1f}"
    )
    print("| killed | API answers again | job running again | job succeeded | attempts |")
    print("|---|---|---|---|---|")
    for row in rows:
        rerun = f"{row['rerun']:.1f} s" if "rerun" in row else "(same attempt)"
        print(f"| {row['victim']} | {row['api']:.1f} s | {rerun} | {row['done']:.1f} s | {row['attempts']:.0f} |")
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
