"""The FastAPI application: `uvicorn --factory api.app:create_app` (settings from the
PANO3D_* environment) or `pano3d serve`."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from api import errors
from api.images import install_pillow_limits
from api.limits import BodySizeLimit
from api.routes import files as files_routes
from api.routes import health, jobs, web
from api.services import Services
from pipeline import __version__
from worker.settings import Settings

#: What a browser page on an allowed origin may send and read (CORS).
_CORS_HEADERS = ["Authorization", "Content-Type", "Idempotency-Key", "Last-Event-ID", "Range", "If-None-Match",
                 "If-Range"]
_CORS_EXPOSED = ["Location", "Retry-After", "Idempotent-Replayed", "ETag", "Content-Range", "Content-Disposition"]


def create_app(settings: Settings | None = None,
               supervision: Callable[[], dict[str, tuple[bool, str]]] | None = None) -> FastAPI:
    """`supervision`: the state of the processes `pano3d serve` keeps alive, for /readyz."""
    settings = settings or Settings.from_env()
    install_pillow_limits(settings.max_image_pixels)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.services = Services.create(settings)
        try:
            yield
        finally:
            await app.state.services.close()

    # docs_url/redoc_url None: FastAPI's own pages load from a CDN; api.routes.web serves local ones.
    app = FastAPI(title="Pano3DComposer", version=__version__, lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="A 360-degree panorama (with masks) or a text prompt in, an editable 3D scene "
                              "(GLB + Gaussian PLY) out, as asynchronous jobs. See docs/service.md.")
    app.state.supervision = supervision
    errors.install(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    if settings.cors_origins:  # added last, so outermost: error answers carry the CORS headers too
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["GET", "HEAD", "POST", "DELETE"], allow_headers=_CORS_HEADERS,
                           expose_headers=_CORS_EXPOSED)
    app.include_router(jobs.router)
    app.include_router(files_routes.router)
    app.include_router(health.router)
    web.install(app, settings)
    return app
