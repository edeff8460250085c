"""Faults and cancellation on the deployment-shaped service: a worker SIGKILLed mid-job,
a running job whose worker vanished for good, duplicate deliveries, cancelling queued
and running jobs (during export too), and job records surviving a Redis restart (AOF);
and `pano3d serve` restarting its killed worker or embedded Redis mid-job."""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import redis
from deployment import wait_for
from service_helpers import FAST, REPO, example_files, service_env, wait_job, wait_ready

from api.client import SseEvent, iter_sse
from service.jobs import JobStore
from service.schemas import TERMINAL, TextRequestInfo
from worker.context import WorkerContext
from worker.lease import Lease
from worker.processes import stop
from worker.redis_server import EmbeddedRedis, free_port
from worker.runjob import DUPLICATE, execute

STAGES = ["segment", "depth", "crops", "generate", "align", "refine", "physics", "background", "compose", "export"]
#: The stage during which the tests kill a worker or cancel a job: with FAST's ICP
#: aligner it takes seconds, the stages before it a fraction of a second.
SLOW = "align"


def submit(c: httpx.Client, options: dict) -> dict:
    r = c.post("/v1/jobs", files=example_files(), data={"options": json.dumps(options)})
    assert r.status_code == 202, r.text
    return r.json()


def follow_until(c: httpx.Client, job_id: str, stage: str, status: str = "started") -> list[SseEvent]:
    """The job's events up to the first progress event `stage` `status`."""
    got = []
    with c.stream("GET", f"/v1/jobs/{job_id}/events", timeout=httpx.Timeout(10.0, read=120.0)) as r:
        for e in iter_sse(r.iter_lines()):
            got.append(e)
            data = json.loads(e.data)
            if e.event == "progress" and (data["stage"], data["status"]) == (stage, status):
                return got
            assert e.event != "done", f"job ended before {stage} {status}: {e.data}"
    raise AssertionError(f"the event stream ended before {stage} {status}")


def all_events(c: httpx.Client, job_id: str) -> list[SseEvent]:
    with c.stream("GET", f"/v1/jobs/{job_id}/events", timeout=httpx.Timeout(10.0, read=120.0)) as r:
        return list(iter_sse(r.iter_lines()))


def stored(deployment, job_id: str) -> list[str]:
    return [o.key for o in deployment.storage().list(f"jobs/{job_id}/")]


def test_a_killed_worker_s_job_is_finished_by_another_exactly_once(deployment):
    with deployment.client("kill") as c:
        job = submit(c, FAST)
        follow_until(c, job["id"], SLOW)
        victim = next(p for p in deployment.workers.procs if p.poll() is None)
        deployment.workers.kill(victim)  # SIGKILL to the worker and its pool child, mid-stage
        deployment.workers.start()
        final = wait_job(c, job["id"])
        evs = all_events(c, job["id"])
    assert final["status"] == "succeeded", final["error"]
    assert final["attempts"] == 2
    statuses = [json.loads(e.data) for e in evs if e.event == "status"]
    assert [s["status"] for s in statuses] == ["queued", "running", "queued", "running"]
    assert "stopped answering" in statuses[2]["message"] and statuses[3]["attempt"] == 2
    assert [e.event for e in evs].count("done") == 1 and evs[-1].event == "done"
    # Each stage ran to its end once: the first attempt's finished stages were restored
    # from their checkpoints by the second, which ran only the rest.
    progress = [json.loads(e.data) for e in evs if e.event == "progress"]
    finished = Counter(p["stage"] for p in progress if p["status"] == "finished")
    assert sorted(finished) == sorted(STAGES) and set(finished.values()) == {1}, finished
    second = progress[next(k for k, p in enumerate(progress) if p["status"] == "skipped") :]
    assert {p["stage"] for p in second if p["status"] == "skipped"} == set(STAGES[: STAGES.index(SLOW)])
    assert [s["name"] for s in final["stages"]] == STAGES
    outputs = sorted(f"jobs/{job['id']}/outputs/{o['name']}" for o in final["outputs"])
    assert [k for k in stored(deployment, job["id"]) if "/outputs/" in k] == outputs
    assert not (deployment.settings.work_dir / job["id"]).exists()


def test_a_running_job_whose_worker_never_returns_fails_after_its_attempts(deployment):
    jobs = JobStore(deployment.redis)
    text = TextRequestInfo(prompt="a bed", seed=0, size=128)
    job = jobs.create(
        jobs.new(
            kind="text",
            queue="cpu",
            text=text,
            owner=deployment.key_ids["kill"],
            attempts=deployment.settings.max_attempts,
        )
    )
    jobs.transition(job.id, "running")  # as if its worker had died holding it: no lease, no message
    with deployment.client("kill") as c:
        final = wait_job(c, job.id)
    assert final["status"] == "failed" and final["error"]["code"] == "worker_lost"
    assert "stopped answering" in final["error"]["message"] and final["error"]["retryable"] is True


def test_a_second_delivery_does_not_run_a_job_while_its_lease_is_held(deployment):
    ctx = WorkerContext.create(deployment.settings)
    job = ctx.jobs.create(
        ctx.jobs.new(
            kind="text",
            queue="cpu",
            text=TextRequestInfo(prompt="a bed", seed=0, size=128),
            owner=deployment.key_ids["kill"],
        )
    )
    lease = Lease(ctx.redis, job.id, deployment.settings.lease_ttl, "test")
    assert lease.acquire()
    try:
        assert execute(job.id, ctx) == DUPLICATE
        assert ctx.jobs.get(job.id).attempts == 0 and ctx.jobs.get(job.id).status == "queued"
    finally:
        lease.release()
        ctx.jobs.transition(job.id, "canceled", expect={"queued"})


def test_cancel_a_queued_and_a_running_job(deployment):
    with deployment.client("cancel") as c:
        running = submit(c, FAST)
        queued = submit(c, FAST)  # behind it: the deployment has one worker process
        follow_until(c, running["id"], SLOW)
        r = c.delete(f"/v1/jobs/{queued['id']}")
        assert r.status_code == 200 and r.json()["status"] == "canceled" and r.json()["finished_at"]
        assert stored(deployment, queued["id"]) == []  # its inputs went at once
        r = c.delete(f"/v1/jobs/{running['id']}")
        assert r.status_code == 202 and r.json()["status"] == "running"
        final = wait_job(c, running["id"])
        evs = all_events(c, running["id"])
        assert c.delete(f"/v1/jobs/{running['id']}").status_code == 200  # canceling again: the same job
        assert wait_job(c, queued["id"])["status"] == "canceled"
    assert final["status"] == "canceled" and final["outputs"] == [] and final["error"] is None
    # It stopped within one stage: no stage started after the cancel request, but the
    # one that may have been starting at that very moment.
    cut = next(k for k, e in enumerate(evs) if e.event == "status" and "cancel requested" in e.data)
    later = [json.loads(e.data) for e in evs[cut:] if e.event == "progress"]
    assert sum(p["status"] == "started" for p in later) <= 1
    assert not any(p["stage"] == "export" for p in later)
    assert stored(deployment, running["id"]) == []
    assert not (deployment.settings.work_dir / running["id"]).exists()


def test_deleting_a_failed_job_removes_its_record(deployment):
    jobs = JobStore(deployment.redis)
    job = jobs.create(
        jobs.new(
            kind="text",
            queue="cpu",
            text=TextRequestInfo(prompt="a bed", seed=0, size=128),
            owner=deployment.key_ids["cancel"],
        )
    )
    jobs.transition(job.id, "failed", error={"code": "internal", "message": "test", "retryable": False})
    with deployment.client("cancel") as c:
        assert c.delete(f"/v1/jobs/{job.id}").status_code == 204
        assert c.get(f"/v1/jobs/{job.id}").status_code == 404
        assert c.delete(f"/v1/jobs/{job.id}").status_code == 404
        assert job.id not in [j["id"] for j in c.get("/v1/jobs").json()["jobs"]]
    assert jobs.get(job.id) is None and not deployment.redis.exists(f"pano3d:job:{job.id}:events")


def test_job_records_and_events_survive_a_redis_restart(tmp_path):
    server = EmbeddedRedis(tmp_path / "redis", persistent=True)  # appendonly yes, as in docker-compose.yml
    server.start()
    try:
        jobs = JobStore(_client(server.url))
        job = jobs.create(jobs.new(kind="panorama", queue="cpu"))
        jobs.transition(job.id, "running")
        jobs.append_event(job.id, "progress", {"stage": "segment"})
        before = (jobs.get(job.id), jobs.r.xrange(f"pano3d:job:{job.id}:events"))
        jobs.r.close()
        server.stop()  # SIGTERM: Redis flushes the append-only file
        server.start()
        jobs = JobStore(_client(server.url))
        assert (jobs.get(job.id), jobs.r.xrange(f"pano3d:job:{job.id}:events")) == before
        assert jobs.r.sismember("pano3d:running", job.id)  # the sweeper still finds it
        jobs.r.close()
    finally:
        server.stop()


def _client(url: str) -> redis.Redis:
    client = redis.Redis.from_url(url)
    wait_for(lambda: client.ping(), 10, "Redis answering")
    return client


def test_cancel_during_export_ends_canceled_with_no_files(deployment):
    with deployment.client("cancel") as c:
        job = submit(c, FAST)
        follow_until(c, job["id"], "export")
        r = c.delete(f"/v1/jobs/{job['id']}")
        assert r.status_code == 202 and r.json()["status"] == "running", r.text
        final = wait_job(c, job["id"])
        evs = all_events(c, job["id"])
    assert final["status"] == "canceled" and final["outputs"] == [] and final["error"] is None, final
    assert [e.event for e in evs].count("done") == 1
    assert stored(deployment, job["id"]) == []
    assert not (deployment.settings.work_dir / job["id"]).exists()


def _child(serve_pid: int, program: str) -> int:
    """The pid of `pano3d serve`'s direct child running `program`."""
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if ppid == serve_pid and program in cmdline:
                return int(entry.name)
    raise AssertionError(f"pano3d serve has no {program} child")


def _final(c: httpx.Client, job_id: str, timeout: float = 240.0) -> dict:
    """The job once it is terminal, read through the outage (503s and refused connections)."""

    def terminal():
        try:
            r = c.get(f"/v1/jobs/{job_id}")
        except httpx.TransportError:
            return None
        return r.json() if r.status_code == 200 and r.json()["status"] in TERMINAL else None

    return wait_for(terminal, timeout, f"job {job_id} ending", interval=0.5)


@pytest.fixture(scope="module")
def supervised(tmp_path_factory) -> Iterator[tuple[str, subprocess.Popen, Path]]:
    """(base URL, process, log) of a `pano3d serve` with its embedded Redis and worker (short leases)."""
    root = tmp_path_factory.mktemp("supervised")
    port = free_port()
    env = service_env() | {"PANO3D_LEASE_TTL": "3", "PANO3D_HEARTBEAT_INTERVAL": "1"}
    log = open(root / "serve.log", "wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            str(root / "data"),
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
        wait_ready(base, proc)
        yield base, proc, root / "serve.log"
    finally:
        stop(proc, [(signal.SIGTERM, 60.0)])
        log.close()


def _restarts(ready: dict, name: str) -> int:
    found = re.search(r"restarted (\d+) time", ready["checks"][f"supervised_{name}"])
    return int(found.group(1)) if found else 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds the children in /proc")
@pytest.mark.parametrize("victim", ["worker", "redis", "pool"])
def test_serve_restarts_a_killed_worker_or_redis_and_the_job_finishes_once(supervised, victim):
    base, proc, log = supervised
    with httpx.Client(base_url=base, timeout=httpx.Timeout(30.0, read=60.0)) as c:
        wait_ready(base, proc)
        before = c.get("/readyz").json()
        job = submit(c, FAST)
        follow_until(c, job["id"], SLOW)
        seen = log.stat().st_size
        target = _child(proc.pid, "redis-server" if victim == "redis" else "celery")
        if victim == "pool":
            target = _child(target, "celery")  # the worker's pool process, which runs the job
        os.kill(target, signal.SIGKILL)  # that process alone, mid-job
        final = _final(c, job["id"])
        wait_ready(base, proc)  # still serving, ready again
        ready = c.get("/readyz").json()
        evs = all_events(c, job["id"])
    text = log.read_text()[seen:]
    assert final["status"] == "succeeded", (final["error"], text[-3000:])
    assert [e.event for e in evs].count("done") == 1 and evs[-1].event == "done"
    if victim == "pool":  # the worker replaced it and the job was recovered, not the worker restarted
        assert _restarts(ready, "worker") == _restarts(before, "worker"), ready
        # Taken over at once from the gone holder; on a loaded machine this test's 3 s lease
        # may lapse first, and then the sweeper requeues it or the broker redelivers it to a
        # plain start: all are recovery, and each says so as the second attempt starts.
        assert f"job {job['id']}: attempt 2; the one before ended without finishing" in text, text
    else:
        assert _restarts(ready, victim) == _restarts(before, victim) + 1, ready
        assert "(last: killed by SIGKILL)" in ready["checks"][f"supervised_{victim}"], ready
        assert f"{victim} killed by SIGKILL; starting it again" in text
    # The killed attempt's finished stages were restored from their checkpoints.
    assert final["attempts"] == 2
    progress = [json.loads(e.data) for e in evs if e.event == "progress"]
    finished = Counter(p["stage"] for p in progress if p["status"] == "finished")
    assert sorted(finished) == sorted(STAGES) and set(finished.values()) == {1}, finished


def _holder(url: str, job_id: str) -> subprocess.Popen:
    """Another process holding job_id's lease (a long one) until it is killed."""
    code = (
        "import sys, time, redis; from worker.lease import Lease; "
        f"lease = Lease(redis.Redis.from_url({url!r}), {job_id!r}, 600, 'test'); "
        "assert lease.acquire(); print('held', flush=True); time.sleep(600)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    return holder


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads processes from /proc")
def test_a_lease_whose_holder_process_is_gone_is_taken_over_at_once(redis_url, rclient):
    holder = _holder(redis_url, "j_lease_takeover")
    try:
        assert not Lease(rclient, "j_lease_takeover", 600, "test").acquire()  # its holder lives
        holder.kill()
        holder.wait()
        lease = Lease(rclient, "j_lease_takeover", 600, "test")
        assert lease.acquire() and lease.took_over  # no waiting for 600 s
        lease.release()
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()
        holder.stdout.close()
    # A lease of another machine (or pid namespace) is never judged this way.
    rclient.set("pano3d:job:j_lease_elsewhere:lease", "w|other-boot/1|999999|00", px=600_000)
    assert not Lease(rclient, "j_lease_elsewhere", 600, "test").acquire()


def test_a_child_that_keeps_dying_is_restarted_with_growing_delays():
    from worker import supervisor as sup
    from worker.processes import spawn

    starts: list[float] = []

    def start() -> subprocess.Popen:
        starts.append(time.monotonic())
        return spawn([sys.executable, "-c", "raise SystemExit(3)"])

    child = sup.Child("crashy", start, start())
    supervisor = sup.Supervisor([child])
    supervisor.start()
    try:
        wait_for(lambda: len(starts) >= 4, 30, "three restarts")
        _, text = supervisor.status()["crashy"]
    finally:
        supervisor.stop()
        supervisor.close()
    child.proc.wait()
    gaps = [b - a for a, b in itertools.pairwise(starts)]
    # Each restart waits twice as long as the one before: 1 s, 2 s, 4 s after the exit.
    assert gaps[0] >= sup.FIRST_DELAY and gaps[1] >= 2 * sup.FIRST_DELAY and gaps[2] >= 4 * sup.FIRST_DELAY, gaps
    assert "exited with code 3" in text and child.restarts >= 3


def test_a_supervisor_never_started_closes_quietly():
    """`pano3d serve` closes its supervisor in a finally: a start-up error before the
    supervisor started (the app failing to build, say) must come out as itself, not as
    "cannot join thread before it is started"."""
    from worker import supervisor as sup

    supervisor = sup.Supervisor([])
    supervisor.stop()
    supervisor.close()
    assert supervisor.status() == {}
