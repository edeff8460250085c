"""API benchmark: submission latency and throughput, job-status and file-download
requests per second, and the queue overhead, against a real service on 127.0.0.1.

Starts its own deployment in a temporary folder: an embedded Redis, `pano3d serve
--api-only` with one API key (the real auth path; the rate limit and the active-job
cap off, since one key sends everything), local storage, and one Celery worker.

1. queue overhead: after one warm-up job, with the worker idle, a text job is submitted and the time from
   just before the POST to its first stage starting is taken from the Redis stream id
   of that progress event (Redis's clock, the same machine's: no SSE delivery time in
   it); each job is canceled after that and ended before the next, `--overhead-jobs`;
2. the worker is stopped (so job runs do not share the 2 cores with the API), then
   with `--clients` concurrent clients (asyncio streams sending prepared HTTP/1.1
   requests, one keep-alive connection each, closed loop: a client sends its next
   request as soon as the last answer has been read, with no pause): text
   submissions, panorama uploads (the example room, about 160 kB with its masks and
   depth), `GET /v1/jobs/{id}` and `GET /v1/jobs/{id}/files/scene.glb`;
   each phase runs `--requests` requests or `--seconds`, whichever comes first, after
   4 unmeasured requests per client (each API process's first requests import what
   they need);
3. the same text submissions with one client: the uncontended latency.

Percentiles are nearest-rank over every request of a phase, timed from writing the
request to reading the last byte of its answer.

Every phase also reports the CPU seconds the API processes used in it (Linux /proc):
requests per CPU second are the requests per second one core of API gives; and the CPU
of the load generator (this process) and of Redis, which share the machine's cores with
the API, so that what the cores allow at most is known: cores / (all CPU per request). With
`--api-workers 1 2 4` the whole bench runs once per count of API processes
(`pano3d serve --api-workers N`), each on a fresh deployment, and a last table shows
the scaling.

    python bench/api_bench.py [--clients 50] [--requests 1000] [--seconds 20] [--api-workers 1 2 4]

Prints a markdown table (and JSON with --json). Load stays on 127.0.0.1 and stops by itself.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import redis

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from api.keys import hash_line, new_key  # noqa: E402
from service.jobs import HEARTBEAT_PREFIX  # noqa: E402
from service.settings import Settings  # noqa: E402
from worker.processes import spawn, stop, worker_command  # noqa: E402
from worker.redis_server import EmbeddedRedis, free_port  # noqa: E402

EXAMPLE = REPO / "examples" / "bedroom"
#: Pipeline options of a job that runs in seconds (the ICP aligner, no refinement, no previews).
QUICK = {
    "crops": {"size": 128},
    "export": {"previews": False, "max_object_gaussians": 1000},
    "align": {"backend": "icp"},
    "refine": {"backend": "none"},
}
PROMPT = "a bedroom with a double bed and two nightstands"


def example_files() -> list[tuple[str, tuple[str, bytes]]]:
    files = [
        ("panorama", ("pano.png", (EXAMPLE / "panoramas" / "pano.png").read_bytes())),
        ("depth", ("pano.png", (EXAMPLE / "depth" / "pano.png").read_bytes())),
    ]
    files += [("masks", (m.name, m.read_bytes())) for m in sorted((EXAMPLE / "masks" / "pano").glob("*.png"))]
    return files


def wait_until(check, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if check():
                return
        except (httpx.TransportError, redis.RedisError):
            pass
        time.sleep(0.1)
    raise RuntimeError(f"{what} within {timeout} s failed")


def until_done(client: httpx.Client, job_id: str) -> dict:
    with client.stream("GET", f"/v1/jobs/{job_id}/events", timeout=httpx.Timeout(10, read=300)) as r:
        event = None
        for line in r.iter_lines():
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event == "done":
                return json.loads(line[6:])
    raise RuntimeError(f"job {job_id}: the event stream ended before done")


def first_stage_ms(client: httpx.Client, job_id: str) -> int:
    """Redis time (ms) of the job's first `started` progress event."""
    with client.stream("GET", f"/v1/jobs/{job_id}/events", timeout=httpx.Timeout(10, read=120)) as r:
        eid, event = None, None
        for line in r.iter_lines():
            if line.startswith("id: "):
                eid = line[4:]
            elif line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event == "progress" and json.loads(line[6:])["status"] == "started":
                return int(eid.split("-")[0])
    raise RuntimeError(f"job {job_id} never started a stage")


def stats(latencies: list[float], wall: float, errors: int) -> dict:
    ms = sorted(x * 1000 for x in latencies)

    def pct(p: float) -> float:
        return ms[min(len(ms) - 1, int(round(p / 100 * (len(ms) - 1))))]

    return {
        "requests": len(ms),
        "errors": errors,
        "per_s": len(ms) / wall,
        "p50_ms": pct(50),
        "p90_ms": pct(90),
        "p99_ms": pct(99),
        "max_ms": ms[-1],
        "mean_ms": statistics.fmean(ms),
    }


def http_request(method: str, path: str, headers: dict[str, str], body: bytes = b"", content_type: str = "") -> bytes:
    """One HTTP/1.1 request as the bytes a keep-alive connection sends."""
    lines = [f"{method} {path} HTTP/1.1", "Host: 127.0.0.1", *(f"{k}: {v}" for k, v in headers.items())]
    if body or method == "POST":
        lines += [f"Content-Length: {len(body)}"] + ([f"Content-Type: {content_type}"] if content_type else [])
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + body


class Connection:
    """One keep-alive HTTP/1.1 connection that sends prepared requests and reads whole
    answers (Content-Length or chunked bodies): the load generator. It costs a fraction
    of a millisecond of CPU a request, where httpx cost more than the API's own (5 ms a
    text submission, measured), and the load generator shares the cores with the API."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.reader, self.writer = reader, writer

    async def send(self, request: bytes) -> int:
        """The answer's status, after its whole body has been read."""
        self.writer.write(request)
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        fields = {}
        for line in lines[1:]:
            name, _, value = line.partition(b":")
            fields[name.strip().lower()] = value.strip()
        if b"content-length" in fields:
            await self.reader.readexactly(int(fields[b"content-length"]))
        elif fields.get(b"transfer-encoding") == b"chunked":
            while True:
                size = int((await self.reader.readline()).split(b";")[0], 16)
                await self.reader.readexactly(size + 2)  # the chunk and its CRLF (the last: the end's CRLF)
                if size == 0:
                    break
        return int(lines[0].split(b" ", 2)[1])


async def load(base: str, clients: int, total: int, seconds: float, request) -> dict:
    """`total` requests (or `seconds`) from `clients` concurrent clients, each a closed
    loop (no pause between an answer and its next request) on its own keep-alive
    connection; request(k) gives the bytes of the k-th request."""
    latencies: list[float] = []
    errors = 0
    issued = 0
    deadline = time.perf_counter() + seconds
    host, port = base.removeprefix("http://").split(":")

    async def one_client(c: Connection) -> None:
        nonlocal issued, errors
        while issued < total and time.perf_counter() < deadline:
            k = issued
            issued += 1
            data = request(k)
            t = time.perf_counter()
            if await c.send(data) >= 400:
                errors += 1
            latencies.append(time.perf_counter() - t)

    connections = [Connection(*await asyncio.open_connection(host, int(port))) for _ in range(clients)]
    try:
        t0 = time.perf_counter()
        # A server that stops answering fails the bench instead of hanging it.
        await asyncio.wait_for(asyncio.gather(*(one_client(c) for c in connections)), seconds + 120)
        return stats(latencies, time.perf_counter() - t0, errors)
    finally:
        for c in connections:
            c.writer.close()


class Service:
    """Redis, the API process and a worker process, in a temporary folder."""

    def __init__(self, root: Path, api_workers: int = 1):
        self.root = root
        self.key = new_key()
        (root / "keys.txt").write_text(hash_line(self.key, "bench") + "\n")
        self.redis = EmbeddedRedis(root / "redis", persistent=False)
        url = self.redis.start()
        self.settings = Settings(
            redis_url=url,
            data_dir=root / "data",
            keys_file=root / "keys.txt",
            rate_limit=0,
            max_active_jobs=0,
            sse_keepalive=1.0,
            heartbeat_interval=1.0,
        )
        self.env = {**os.environ, **self.settings.to_env()}
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.api = spawn(
            [
                sys.executable,
                "-m",
                "pipeline.cli",
                "serve",
                "--api-only",
                "--allow-root",
                "--port",
                str(self.port),
                "--redis-url",
                url,
                "--api-workers",
                str(api_workers),
                "--log-level",
                "warning",
            ],
            env=self.env,
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=open(root / "api.log", "wb"),
        )
        self.worker = spawn(
            worker_command(1, "bench@%h"),
            env=self.env,
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=open(root / "worker.log", "wb"),
        )
        client = redis.Redis.from_url(url)
        wait_until(lambda: any(client.scan_iter(match=HEARTBEAT_PREFIX + "bench@*")), 120, "the worker starting")
        wait_until(lambda: httpx.get(self.base + "/readyz", timeout=2).status_code == 200, 120, "the API starting")

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.key}"}

    def stop_worker(self) -> None:
        stop(self.worker, [(signal.SIGTERM, 30.0)])

    def close(self) -> None:
        stop(self.api, [(signal.SIGTERM, 15.0)])
        if self.worker.poll() is None:
            self.stop_worker()
        self.redis.stop()


def family_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of `pid` and every live process below it (Linux /proc)."""
    tick = os.sysconf("SC_CLK_TCK")
    stats: dict[int, tuple[int, float]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            stats[int(entry.name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / tick)
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        total += stats.get(p, (0, 0.0))[1]
        todo += [c for c, (ppid, _) in stats.items() if ppid == p]
    return total


def queue_overhead(svc: Service, n: int) -> dict:
    """ms from submission to the first stage starting, with the worker idle."""
    samples = []
    with httpx.Client(base_url=svc.base, headers=svc.headers, timeout=60) as c:
        for k in range(n):
            t0 = time.time()
            job = c.post("/v1/jobs/text", json={"prompt": PROMPT, "seed": k, "size": 128, "options": QUICK}).json()
            samples.append(first_stage_ms(c, job["id"]) - t0 * 1000)
            c.delete(f"/v1/jobs/{job['id']}")
            until_done(c, job["id"])  # the worker is idle again before the next one
    return {"jobs": n, "p50_ms": statistics.median(samples), "max_ms": max(samples), "min_ms": min(samples)}


def run(args) -> dict:
    runs = {n: run_one(args, n) for n in args.api_workers}
    return {"machine": next(iter(runs.values()))["machine"], "clients": args.clients, "runs": runs}


def run_one(args, api_workers: int) -> dict:
    results: dict = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "clients": args.clients,
        "api_workers": api_workers,
    }
    with tempfile.TemporaryDirectory(prefix="pano3d-bench-") as tmp:
        svc = Service(Path(tmp), api_workers)
        try:
            results["load_before"] = os.getloadavg()[0]
            # One job first: it leaves files to download and warms the worker up (its
            # pool process loads the pipeline after it has reported ready).
            with httpx.Client(base_url=svc.base, headers=svc.headers, timeout=60) as c:
                r = c.post("/v1/jobs", files=example_files(), data={"options": json.dumps(QUICK)})
                done = until_done(c, r.json()["id"])
            assert done["status"] == "succeeded", done
            results["queue_overhead"] = queue_overhead(svc, args.overhead_jobs)
            glb = next(o for o in done["outputs"] if o["name"] == "scene.glb")
            results["glb_bytes"] = glb["size"]
            svc.stop_worker()

            auth = svc.headers
            upload = httpx.Request("POST", svc.base + "/v1/jobs", files=example_files())
            upload_body, upload_type = upload.read(), upload.headers["content-type"]

            def submit_text(k: int) -> bytes:
                body = json.dumps({"prompt": PROMPT, "seed": k, "size": 128}).encode()
                return http_request("POST", "/v1/jobs/text", auth, body, "application/json")

            def submit_upload(k: int) -> bytes:
                return http_request("POST", "/v1/jobs", auth, upload_body, upload_type)

            def status(k: int) -> bytes:
                return http_request("GET", f"/v1/jobs/{done['id']}", auth)

            def download(k: int) -> bytes:
                return http_request("GET", glb["url"], auth)

            phases = [
                ("submit text (JSON)", args.clients, args.requests, submit_text),
                ("submit panorama upload (multipart)", args.clients, args.requests, submit_upload),
                ("GET job status", args.clients, args.requests, status),
                ("GET scene.glb", args.clients, args.requests, download),
                ("submit text, 1 client", 1, args.requests // 4, submit_text),
            ]
            for name, clients, total, request in phases:
                # Unmeasured first: every API process's first requests import what they need.
                asyncio.run(load(svc.base, clients, 4 * clients, args.seconds, request))
                cpu = family_cpu_seconds(svc.api.pid)
                redis_cpu, client_cpu = family_cpu_seconds(svc.redis.proc.pid), time.process_time()
                r = asyncio.run(load(svc.base, clients, total, args.seconds, request))
                r["api_cpu_s"] = family_cpu_seconds(svc.api.pid) - cpu
                r["client_cpu_s"] = time.process_time() - client_cpu
                r["redis_cpu_s"] = family_cpu_seconds(svc.redis.proc.pid) - redis_cpu
                r["per_cpu_s"] = r["requests"] / max(r["api_cpu_s"], 1e-9)
                r["uptime"] = os.getloadavg()
                results[name] = r
            results["load_after"] = os.getloadavg()[0]
        finally:
            svc.close()
    return results


def table(results: dict) -> str:
    lines = []
    for n, one in results["runs"].items():
        lines += [
            f"{n} API process(es); {one['machine']}; load average {one['load_before']:.1f} before, "
            f"{one['load_after']:.1f} after.",
            "",
            "| what | clients | requests | per second | p50 | p90 | p99 | errors | API CPU ms per request | "
            "per API CPU s | client + Redis CPU ms per request | load average |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, r in one.items():
            if isinstance(r, dict) and "per_s" in r:
                clients = 1 if name.endswith("1 client") else one["clients"]
                n = r["requests"]
                lines.append(
                    f"| {name} | {clients} | {n} | {r['per_s']:.0f} | {r['p50_ms']:.1f} ms | "
                    f"{r['p90_ms']:.1f} ms | {r['p99_ms']:.1f} ms | {r['errors']} | {1000 * r['api_cpu_s'] / n:.1f} | "
                    f"{r['per_cpu_s']:.0f} | {1000 * r['client_cpu_s'] / n:.1f} + {1000 * r['redis_cpu_s'] / n:.1f} | "
                    f"{r['uptime'][0]:.1f} |"
                )
        q = one["queue_overhead"]
        lines += [
            "",
            f"Queue overhead (submit to first stage started, idle worker, {q['jobs']} jobs): median "
            f"{q['p50_ms']:.0f} ms, min {q['min_ms']:.0f} ms, max {q['max_ms']:.0f} ms. scene.glb: "
            f"{one['glb_bytes'] / 1024:.0f} KiB.",
            "",
        ]
    if len(results["runs"]) > 1:
        name = "submit text (JSON)"
        lines += [
            f"Scaling, {name}, {results['clients']} clients:",
            "",
            "| API processes | per second | p50 | p99 | per API CPU s | load average |",
            "|---|---|---|---|---|---|",
        ]
        for n, one in results["runs"].items():
            r = one[name]
            lines.append(
                f"| {n} | {r['per_s']:.0f} | {r['p50_ms']:.1f} ms | {r['p99_ms']:.1f} ms | {r['per_cpu_s']:.0f} | "
                f"{r['uptime'][0]:.1f} |"
            )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--requests", type=int, default=1000, help="requests per phase (at most)")
    p.add_argument("--seconds", type=float, default=20.0, help="seconds per phase (at most)")
    p.add_argument("--overhead-jobs", type=int, default=10)
    p.add_argument(
        "--api-workers", type=int, nargs="+", default=[1], help="API process counts to measure, e.g. 1 2 4 (default 1)"
    )
    p.add_argument("--json", action="store_true", help="print the raw results as JSON too")
    args = p.parse_args()
    results = run(args)
    if args.json:
        print(json.dumps(results, indent=2))
    print(table(results))


if __name__ == "__main__":
    main()
