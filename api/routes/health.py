"""Liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, PlainTextResponse

from api.metrics import render_metrics
from api.services import Services, services
from worker.jobs import HEARTBEAT_PREFIX
from worker.storage import StorageError

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The API process is up")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


def live_workers(svc: Services) -> int:
    return sum(1 for _ in svc.redis.scan_iter(match=HEARTBEAT_PREFIX + "*", count=100))


@router.get("/readyz", summary="Redis and storage reachable, at least one worker alive, Redis pools not full, "
                               "supervised processes up",
            responses={503: {"description": "not ready: {code, message, checks}"}})
def readyz(request: Request, svc: Services = Depends(services)) -> JSONResponse:
    checks: dict[str, tuple[bool, str]] = {}
    if request.app.state.supervision is not None:  # pano3d serve: its worker and embedded Redis
        checks |= {f"supervised_{name}": state for name, state in request.app.state.supervision().items()}
    try:
        svc.redis.ping()
        checks["redis"] = (True, "ok")
        n = live_workers(svc)
        checks["workers"] = (n > 0, f"{n} alive" if n else "none alive (start one: celery -A worker.celery_app worker)")
    except Exception as exc:  # readiness reports every failure as text, it never raises
        checks["redis"] = (False, f"unreachable: {exc}")
    pool = svc.aredis.connection_pool
    checks["redis_pool"] = (pool.in_use < pool.max_connections, svc.request_pool())
    checks["streams"] = (True, svc.streams.describe())  # a full stream pool leaves requests working
    try:
        svc.storage.check()
        checks["storage"] = (True, "ok")
    except StorageError as exc:
        checks["storage"] = (False, str(exc))
    body = {name: text for name, (_, text) in checks.items()}
    failing = [f"{name}: {text}" for name, (ok, text) in checks.items() if not ok]
    if failing:
        return JSONResponse({"code": "not_ready", "message": "; ".join(failing), "checks": body}, status_code=503)
    return JSONResponse({"status": "ready", "checks": body})


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus text format")
def metrics(svc: Services = Depends(services)) -> PlainTextResponse:
    return PlainTextResponse(render_metrics(svc.redis, live_workers(svc)),
                             media_type="text/plain; version=0.0.4; charset=utf-8")
