"""The browser side: the page at `/` (and `/jobs/<id>`), its scripts, the JavaScript
packages it uses, and the API docs (`/docs`, `/redoc`), all served from this process.

Nothing comes from a CDN: three.js, Spark, Swagger UI and ReDoc are the npm packages
of `tools/web`, installed by `make install` (`npm install --prefix tools/web`) and
served here from their `node_modules` (`PANO3D_WEB_MODULES` points elsewhere). Without
them the page still submits and follows jobs and says that the 3D viewer is missing,
and `/docs` says how to install it; `/openapi.json` needs nothing.
"""

from __future__ import annotations

import json
import logging
from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter, Depends, FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

import pipeline
from api.auth import caller
from service.settings import Settings

log = logging.getLogger("pano3d.api")

#: The shipped asset library (PANO3D_ASSET_LIBRARY replaces it).
DEFAULT_LIBRARY = Path(pipeline.__file__).resolve().parent / "assets" / "data" / "kenney"
#: The source checkout's npm folder (used when PANO3D_WEB_MODULES is unset).
SOURCE_MODULES = Path(__file__).resolve().parents[2] / "tools" / "web" / "node_modules"
#: URL prefix -> folder inside node_modules. Only these folders are served.
VENDOR = {
    "/static/vendor/three/build": "three/build",
    "/static/vendor/three/addons": "three/examples/jsm",
    "/static/vendor/spark": "@sparkjsdev/spark/dist",
    "/static/vendor/swagger-ui": "swagger-ui-dist",
    "/static/vendor/redoc": "redoc/bundles",
}
_MISSING = """<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{title}</title></head>
<body style="font: 15px/1.4 system-ui, sans-serif; max-width: 40rem; margin: 2rem auto">
<h1>{title}</h1><p>{what} is not installed on this server: its npm package comes with
<code>make install</code> (<code>npm install --prefix tools/web</code>), which needs npm.
The API description itself is at <a href="/openapi.json">/openapi.json</a>.</p></body></html>"""


def web_modules(settings: Settings) -> Path:
    return settings.web_modules or SOURCE_MODULES


def install(app: FastAPI, settings: Settings) -> None:
    """Add the page, its static files and the offline API docs to `app` (created with
    docs_url=None and redoc_url=None, so FastAPI's CDN pages are not there)."""
    modules = web_modules(settings)
    app.mount("/static/app", StaticFiles(directory=str(files("api").joinpath("web"))), name="web-app")
    for prefix, folder in VENDOR.items():
        if (modules / folder).is_dir():  # without npm these answer 404, and the page says what is missing
            app.mount(prefix, StaticFiles(directory=modules / folder), name=prefix)
    app.include_router(_router(modules, app.openapi_url or "/openapi.json"))
    app.include_router(labels_router(settings))


def _router(modules: Path, openapi_url: str) -> APIRouter:
    router = APIRouter(include_in_schema=False)
    page = files("api").joinpath("web", "index.html").read_text()

    @router.get("/", response_class=HTMLResponse)
    def index() -> str:
        return page

    @router.get("/jobs/{job_id}", response_class=HTMLResponse)
    def job_page(job_id: str) -> str:
        return page  # the script reads the id from the path

    @router.get("/docs", response_class=HTMLResponse)
    def swagger() -> HTMLResponse:
        if not (modules / "swagger-ui-dist" / "swagger-ui-bundle.js").is_file():
            return HTMLResponse(_MISSING.format(title="Pano3DComposer API docs", what="Swagger UI"))
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title="Pano3DComposer API",
            swagger_js_url="/static/vendor/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url="/static/vendor/swagger-ui/swagger-ui.css",
            swagger_favicon_url="/static/vendor/swagger-ui/favicon-32x32.png",
        )

    @router.get("/redoc", response_class=HTMLResponse)
    def redoc() -> HTMLResponse:
        if not (modules / "redoc" / "bundles" / "redoc.standalone.js").is_file():
            return HTMLResponse(_MISSING.format(title="Pano3DComposer API reference", what="ReDoc"))
        page = get_redoc_html(
            openapi_url=openapi_url,
            title="Pano3DComposer API",
            redoc_js_url="/static/vendor/redoc/redoc.standalone.js",
            redoc_favicon_url="/static/vendor/swagger-ui/favicon-32x32.png",
            with_google_fonts=False,
        )
        # ReDoc's sidebar shows a logo from its CDN; images from elsewhere stay unasked for.
        page.headers["Content-Security-Policy"] = "img-src 'self' data: blob:"
        return page

    return router


class Labels(BaseModel):
    labels: list[str] = Field(description="object labels the asset library knows (labels and synonyms), sorted")


def library_labels(folder: Path) -> list[str]:
    """Labels and synonyms of the catalogue in `folder`, sorted (lower case, single spaces,
    as pipeline.assets.catalogue normalises them). Read as plain JSON: the API process
    does not load the asset library (its meshes need trimesh); a catalogue that cannot
    be read gives no labels, and the worker reports the problem with the first job."""
    try:
        assets = json.loads((folder / "catalogue.json").read_text())["assets"]
        names = [a["label"] for a in assets] + [s for a in assets for s in a.get("synonyms", [])]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("no labels for the page: the asset catalogue in %s cannot be read (%s)", folder, exc)
        return []
    return sorted({" ".join(n.lower().split()) for n in names})


def labels_router(settings: Settings) -> APIRouter:
    """`GET /v1/labels`: what a box or mask may be called and still find a library asset
    (the page offers them; any other label is allowed too)."""
    labels = Labels(labels=library_labels(settings.asset_library or DEFAULT_LIBRARY))
    router = APIRouter(prefix="/v1", tags=["labels"], dependencies=[Depends(caller)])

    @router.get("/labels", response_model=Labels, summary="Object labels of the asset library")
    def get_labels() -> Labels:
        return labels

    return router
