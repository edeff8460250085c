"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from api.deps import ServicesDep
from api.metrics import render_metrics
from api.services import Services
from service.jobs import HEARTBEAT_PREFIX
from service.storage import StorageError, free_bytes

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The API process is up")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


def redis_persistence(svc: Services) -> tuple[bool, str]:
    """Whether Redis can still save: a failed RDB save or AOF write makes it refuse
    every write (MISCONF) while PING still answers."""
    info = svc.redis.info("persistence")
    failed = [
        f"{name} {info[name]}"
        for name in ("rdb_last_bgsave_status", "aof_last_write_status")
        if info.get(name, "ok") != "ok"
    ]
    if failed:
        return False, f"cannot save its data ({', '.join(failed)}; disk full?) and refuses writes"
    return True, "ok"


def disk(svc: Services) -> tuple[bool, str]:
    free, reserve = free_bytes(svc.settings.data_dir), svc.settings.disk_reserve_bytes
    text = f"{free / 2**20:.0f} MiB free"
    if free < reserve:
        return False, f"{text}, below the reserve of {reserve / 2**20:.0f} MiB (PANO3D_DISK_RESERVE_BYTES)"
    return True, text


def live_workers(svc: Services) -> int:
    return sum(1 for _ in svc.redis.scan_iter(match=HEARTBEAT_PREFIX + "*", count=100))


def learned_backends() -> str:
    """Which learned backends and backend options ("background.layout=horizon") this API
    process sees as ready (`pipeline.registry.learned_readiness`, `option_readiness`:
    packages found and weight files present, no model loaded, so a probe costs a few
    file lookups). Information, never a failure: the CPU defaults need
    none; it is what the check of an upload with no instances sees."""
    from pipeline import registry

    named = [(f"{b.stage}.{b.name}", av) for b, av in registry.learned_readiness()]
    parts = [
        f"{name} " + ("ready" if av.ok else f"not ready ({av.reason})")
        for name, av in named + registry.option_readiness()
    ]
    return "; ".join(parts) or "none registered"


@router.get(
    "/readyz",
    summary="Redis reachable and saving, storage reachable, disk above its reserve, a worker "
    "alive, Redis pools not full, supervised processes up; which learned backends are ready",
    responses={503: {"description": "not ready: {code, message, checks}"}},
)
def readyz(request: Request, svc: ServicesDep) -> JSONResponse:
    checks: dict[str, tuple[bool, str]] = {}
    if request.app.state.supervision is not None:  # pano3d serve: its worker and embedded Redis
        checks |= {f"supervised_{name}": state for name, state in request.app.state.supervision().items()}
    try:
        svc.redis.ping()
        checks["redis"] = redis_persistence(svc)
        n = live_workers(svc)
        checks["workers"] = (n > 0, f"{n} alive" if n else "none alive (start one: celery -A worker.celery_app worker)")
    except Exception as exc:  # readiness reports every failure as text, it never raises
        # A Redis whose last save failed answers even PING with MISCONF.
        misconf = str(exc).startswith("MISCONF")
        checks["redis"] = (
            False,
            f"cannot save its data and refuses writes ({exc})" if misconf else f"unreachable: {exc}",
        )
    pool = svc.requests_pool
    checks["redis_pool"] = (pool.in_use < pool.max_connections, svc.request_pool())
    checks["streams"] = (True, svc.streams.describe())  # a full stream pool leaves requests working
    try:
        svc.storage.check()
        checks["storage"] = (True, "ok")
    except StorageError as exc:
        checks["storage"] = (False, str(exc))
    checks["disk"] = disk(svc)
    checks["learned_backends"] = (True, learned_backends())
    body = {name: text for name, (_, text) in checks.items()}
    failing = [f"{name}: {text}" for name, (ok, text) in checks.items() if not ok]
    if failing:
        return JSONResponse({"code": "not_ready", "message": "; ".join(failing), "checks": body}, status_code=503)
    return JSONResponse({"status": "ready", "checks": body})


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus text format")
def metrics(svc: ServicesDep) -> PlainTextResponse:
    return PlainTextResponse(
        render_metrics(svc.redis, live_workers(svc)), media_type="text/plain; version=0.0.4; charset=utf-8"
    )
