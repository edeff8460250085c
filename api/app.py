"""The FastAPI application: `uvicorn --factory api.app:create_app` (settings from the
PANO3D_* environment) or `pano3d serve`."""

from __future__ import annotations

import gc
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.routing import BaseRoute, Match, Mount, Route
from starlette.types import Scope

from api import errors
from api.images import install_pillow_limits
from api.limits import BodySizeLimit
from api.routes import files as files_routes
from api.routes import health, jobs, web
from api.services import Services
from pipeline import __version__
from service.settings import Settings

#: What a browser page on an allowed origin may send and read (CORS).
_CORS_HEADERS = [
    "Authorization",
    "Content-Type",
    "Idempotency-Key",
    "Last-Event-ID",
    "Range",
    "If-None-Match",
    "If-Range",
]
_CORS_EXPOSED = ["Location", "Retry-After", "Idempotent-Replayed", "ETag", "Content-Range", "Content-Disposition"]
#: Methods a route of this app may serve, in the order `Allow` lists them.
_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def allowed_methods(app: FastAPI, scope: Scope) -> list[str]:
    """The `Allow` of a 405: every method of the resource at the request's path (the
    router's own lists only the first matching route's). The resource is named by the
    routes that match the path with the fewest parameters, so /v1/jobs/text is the
    text-job resource, not a job named "text"; static folders answer GET and HEAD."""
    path = scope["path"]
    matching = [r for r in _routes(app.router.routes) if isinstance(r, Route) and r.path_regex.match(path)]
    if not matching:
        # As the app saw the request: a mount's handling has moved root_path into the mount.
        probe = {**scope, "path_params": {}, "root_path": scope.get("app_root_path", "")}
        static = any(
            isinstance(r, Mount) and isinstance(r.app, StaticFiles) and r.matches(probe)[0] is Match.FULL
            for r in app.router.routes
        )
        return ["GET", "HEAD"] if static else []
    fewest = min(len(r.param_convertors) for r in matching)
    methods = set().union(*(r.methods or set() for r in matching if len(r.param_convertors) == fewest))
    return [m for m in _METHODS if m in methods]


def _routes(routes: list[BaseRoute]) -> Iterator[BaseRoute]:
    """Every route, those of included routers too (FastAPI keeps an include as one
    entry holding the router)."""
    for route in routes:
        inner = getattr(route, "original_router", None)
        yield from _routes(inner.routes) if inner is not None else (route,)


async def _method_not_allowed(request: Request, _: Exception) -> JSONResponse:
    allow = ", ".join(allowed_methods(request.app, request.scope))
    return JSONResponse(
        {
            "code": "method_not_allowed",
            "message": f"{request.method} is not served here; {request.url.path} answers {allow}",
        },
        status_code=405,
        headers={"Allow": allow},
    )


def create_app(
    settings: Settings | None = None, supervision: Callable[[], dict[str, tuple[bool, str]]] | None = None
) -> FastAPI:
    """`supervision`: the state of the processes `pano3d serve` keeps alive, for /readyz."""
    settings = settings or Settings.from_env()
    install_pillow_limits(settings.max_image_pixels)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.services = Services.create(settings)
        # Everything loaded so far lives as long as the process: out of the collector's
        # sight, a full collection has far fewer objects to walk (a latency tail otherwise).
        gc.freeze()
        try:
            yield
        finally:
            await app.state.services.close()

    # docs_url/redoc_url None: FastAPI's own pages load from a CDN; api.routes.web serves local ones.
    app = FastAPI(
        title="Pano3DComposer",
        version=__version__,
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        description="A 360-degree panorama (with masks) or a text prompt in, an editable 3D scene "
        "(GLB + Gaussian PLY) out, as asynchronous jobs. See docs/service.md.",
    )
    app.state.supervision = supervision
    errors.install(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    if settings.cors_origins:  # added last, so outermost: error answers carry the CORS headers too
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "HEAD", "POST", "DELETE"],
            allow_headers=_CORS_HEADERS,
            expose_headers=_CORS_EXPOSED,
        )
    app.add_exception_handler(405, _method_not_allowed)
    app.include_router(jobs.router)
    app.include_router(files_routes.router)
    app.include_router(health.router)
    web.install(app, settings)
    return app
