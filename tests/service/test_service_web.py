"""The page, its scripts and the API docs come from this server, never a CDN; without
the npm packages the docs pages say how to install them."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient

from api.app import create_app
from service.settings import Settings

LOCAL = re.compile(r'(?:src|href)="([^"]+)"')


def test_page_and_job_page_are_served(client):
    page = client.get("/")
    assert page.status_code == 200 and "/static/app/app.js" in page.text
    assert client.get("/jobs/j_000000000000_0000000000").text == page.text  # a job's own address
    for url in (u for u in LOCAL.findall(page.text) if u != "#"):
        assert url.startswith("/"), f"the page loads {url} from elsewhere"
        assert client.get(url).status_code == 200, url
    imports = re.findall(r'"(/static/vendor/[^"]+)"', page.text)  # the import map
    files = [u + "loaders/GLTFLoader.js" if u.endswith("/") else u for u in imports]
    assert len(files) == 3 and all(client.get(u).status_code == 200 for u in files), files


def test_docs_load_only_local_files(client):
    for path, script in (("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")):
        html = client.get(path).text
        urls = LOCAL.findall(html)
        assert any(u.endswith(script) for u in urls), urls
        assert all(u.startswith("/") for u in urls), urls
        assert all(client.get(u).status_code == 200 for u in urls)
    assert "img-src 'self'" in client.get("/redoc").headers["content-security-policy"]


def test_only_the_listed_package_folders_are_served(client):
    assert client.get("/static/vendor/three/build/three.module.js").status_code == 200
    for path in (
        "/static/vendor/three/package.json",
        "/static/vendor/three/build/../package.json",
        "/static/vendor/three/build/%2e%2e/%2e%2e/redoc/package.json",
        "/static/vendor/core-js/index.js",
    ):
        assert client.get(path).status_code == 404, path


def test_labels_list_the_asset_library(client):
    from pipeline.assets import AssetLibrary

    assets = AssetLibrary.default().catalogue.assets  # as the worker reads them
    labels = client.get("/v1/labels").json()["labels"]
    assert labels == sorted({a.label for a in assets} | {s for a in assets for s in a.synonyms})
    assert {"bed", "nightstand"} <= set(labels)


def test_without_the_npm_packages_the_docs_say_how_to_install_them(tmp_path):
    app = create_app(Settings(data_dir=tmp_path / "data", web_modules=tmp_path / "no_node_modules"))
    with TestClient(app) as c:
        for path in ("/docs", "/redoc"):
            r = c.get(path)
            assert r.status_code == 200 and "make install" in r.text and "/openapi.json" in r.text
        assert c.get("/static/vendor/three/build/three.module.js").status_code == 404
        assert c.get("/").status_code == 200 and c.get("/static/app/viewer.js").status_code == 200
