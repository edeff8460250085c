"""The web page in a real browser (Debian's Chromium through Playwright, never a
downloaded one) against the session's `pano3d serve`: draw two boxes on a synthetic
room's panorama, one across the seam, submit, follow the job to `done`, see the scene
in the 3D viewer and pick an object, read /docs offline, delete the job.

Every request to another host is refused, so nothing may come from a CDN.
Screenshots of each step go to out/browser/ (test artifacts).
"""

from __future__ import annotations

import base64
import io
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from service_helpers import FAST, REPO

from api.routes.web import SOURCE_MODULES
from pipeline.io.boxes import mask_box

playwright = pytest.importorskip(
    "playwright.sync_api", reason="the browser tests need the playwright package (pip install -e '.[dev]')"
)
CHROMIUM = Path("/usr/bin/chromium")
pytestmark = [
    pytest.mark.skipif(not CHROMIUM.exists(), reason="no /usr/bin/chromium (apt-get install chromium; .ci/run does)"),
    pytest.mark.skipif(
        not (SOURCE_MODULES / "three").is_dir(),
        reason="no tools/web/node_modules (make install runs npm install --prefix tools/web)",
    ),
]
ARTIFACTS = REPO / "out" / "browser"
#: The page's width is capped (72rem), so a wide window leaves room to drag past the panorama's edges.
VIEWPORT = {"width": 1600, "height": 1000}
OPTIONS = {**FAST, "export": {**FAST["export"], "previews": True}, "background": {"gaussian_height": 128}}
CLEAR = (0x20, 0x24, 0x2A)  # the viewer's background colour (api/web/viewer.js)


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> tuple[Path, dict[str, tuple[float, float, float, float]]]:
    """A synthetic bedroom's panorama turned so that the bed crosses the seam, and the
    tight boxes of its objects there ({instance: (x0, y0, x1, y1)}, x0 > x1 wraps)."""
    out = tmp_path_factory.mktemp("room")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "synth",
            "--seed",
            "3",
            "--room",
            "bedroom",
            "--objects",
            "3",
            "--size",
            "256",
            "--out",
            str(out / "scene"),
        ],
        check=True,
        cwd=REPO,
        capture_output=True,
    )
    masks = {m.stem: np.asarray(Image.open(m)) > 0 for m in sorted((out / "scene" / "masks" / "pano").glob("*.png"))}
    assert "bed_0" in masks, sorted(masks)
    W = masks["bed_0"].shape[1]
    x0, _, x1, _ = mask_box(masks["bed_0"])
    shift = W - int((x0 + x1) / 2)  # the bed's middle column to column 0
    pano = np.roll(np.asarray(Image.open(out / "scene" / "panoramas" / "pano.png")), shift, axis=1)
    Image.fromarray(pano).save(out / "pano.png")
    boxes = {name: mask_box(np.roll(m, shift, axis=1)) for name, m in masks.items()}
    assert boxes["bed_0"][0] > boxes["bed_0"][2], "the bed must cross the seam"
    return out / "pano.png", boxes


def shot(page, name: str) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)


def canvas_pixels(page) -> np.ndarray:
    url = page.evaluate(
        "() => { window.pano3dViewer.draw(); return window.pano3dViewer.renderer.domElement.toDataURL(); }"
    )
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB")).astype(int)


def drag(page, start: tuple[float, float], end: tuple[float, float]) -> None:
    page.mouse.move(*start)
    page.mouse.down()
    for t in np.linspace(0, 1, 8)[1:]:
        page.mouse.move(start[0] + (end[0] - start[0]) * t, start[1] + (end[1] - start[1]) * t)
    page.mouse.up()


def test_draw_boxes_follow_the_job_view_it_in_3d_and_delete_it(server, client, settings, room):
    pano, boxes = room
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=str(CHROMIUM),
            args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
        )
        try:
            context = browser.new_context(viewport=VIEWPORT)
            elsewhere: list[str] = []

            def only_this_server(route):
                if route.request.url.startswith(server):
                    return route.continue_()
                elsewhere.append(route.request.url)
                return route.abort()

            context.route("**/*", only_this_server)
            page = context.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(server + "/")
            t = time.perf_counter()
            job = _draw_and_submit(page, pano, boxes)
            steps = {"draw": time.perf_counter() - t}
            _watch(page, job)
            steps["job"] = time.perf_counter() - t - sum(steps.values())
            _viewer(page, client, job)
            steps["viewer"] = time.perf_counter() - t - sum(steps.values())
            _docs(context, server)
            steps["docs"] = time.perf_counter() - t - sum(steps.values())
            _delete(page, client, settings, job)
            print(" ".join(f"{k} {v:.1f} s" for k, v in steps.items()))
            assert not elsewhere, f"the page asked other hosts: {elsewhere}"
            assert not errors, errors
        finally:
            browser.close()


def _draw_and_submit(page, pano: Path, boxes: dict) -> dict:
    page.set_input_files("#panorama", str(pano))
    page.wait_for_function("() => document.getElementById('pano-img').naturalWidth > 0")
    img = page.locator("#pano-img").bounding_box()
    W, H = page.evaluate(
        "() => [document.getElementById('pano-img').naturalWidth, document.getElementById('pano-img').naturalHeight]"
    )

    def at(x: float, y: float) -> tuple[float, float]:  # panorama pixels -> page coordinates
        return img["x"] + x / W * img["width"], img["y"] + y / H * img["height"]

    page.fill("#new-label", "nightstand")
    x0, y0, x1, y1 = boxes["nightstand_0"]
    drag(page, at(x0, y0), at(x1, y1))
    # The bed: from its left edge rightwards, past the panorama's right edge, to its right edge beyond the seam.
    page.fill("#new-label", "bed")
    x0, y0, x1, y1 = boxes["bed_0"]
    drag(page, at(x0, y0), at(x1 + W, y1))
    # A third box, resized by its corner handle, then deleted.
    page.fill("#new-label", "lamp")
    drag(page, at(30, 20), at(60, 50))
    before = page.locator("#box-list li").nth(2).locator("code").text_content()
    handle = page.locator(".box.selected .handle.se").bounding_box()
    drag(page, (handle["x"] + 5, handle["y"] + 5), (handle["x"] + 25, handle["y"] + 15))
    after = page.locator("#box-list li").nth(2).locator("code").text_content()
    assert before != after, "resizing changed nothing"
    lamp = page.locator(".box.selected").bounding_box()
    drag(
        page,
        (lamp["x"] + lamp["width"] / 2, lamp["y"] + lamp["height"] / 2),
        (lamp["x"] + lamp["width"] / 2 + 40, lamp["y"] + lamp["height"] / 2),
    )
    moved = json.loads(page.locator("#box-list li").nth(2).locator("code").text_content().split(" ", 1)[1])
    assert abs(moved[0] - json.loads(after.split(" ", 1)[1])[0] - 40 * W / img["width"]) < 1.5, (after, moved)
    shot(page, "1-boxes")
    page.locator(".box.selected .tag button").click()
    items = page.locator("#box-list li code").all_text_contents()
    assert len(items) == 2, items
    drawn = {m.group(1): json.loads(m.group(2)) for m in (re.match(r"(\S+) (\[.*?\])", t) for t in items)}
    assert set(drawn) == {"nightstand_0", "bed_0"}
    assert "wraps across the seam" in items[1] and drawn["bed_0"][0] > drawn["bed_0"][2]
    for name, got in drawn.items():  # drawn by mouse: within a few pixels of the masks' boxes
        assert np.allclose(got, boxes[name], atol=W / img["width"] * 2 + 1), (name, got, boxes[name])
    page.fill("#options", json.dumps(OPTIONS))
    # Every title the job view shows, to check that it names the running stage.
    page.evaluate("""() => { window.titles = []; new MutationObserver(() => window.titles.push(
        document.getElementById('title').textContent)).observe(document.getElementById('title'),
        { childList: true, characterData: true, subtree: true }); }""")
    with page.expect_response(lambda r: r.url.endswith("/v1/jobs") and r.request.method == "POST") as answer:
        page.click("#submit-upload")
    assert answer.value.status == 202, answer.value.text()
    return answer.value.json()


def _watch(page, job: dict) -> None:
    page.wait_for_selector(
        ", ".join(f"#title[data-status={s}]" for s in ("succeeded", "failed", "canceled")), timeout=300_000
    )  # a loaded 2-core machine is slow
    shot(page, "2-done")
    assert page.get_attribute("#title", "data-status") == "succeeded", page.text_content("#log")
    assert page.url.endswith(f"/jobs/{job['id']}")
    titles = page.evaluate("() => window.titles")
    assert any(re.search(r": running \u2014 \w+", t) for t in titles), titles
    stages = page.locator("#stages tbody tr td:first-child").all_text_contents()
    assert stages[:2] == ["segment", "depth"] and "export" in stages, stages
    objects = page.locator("#objects tbody tr").all_text_contents()
    assert len(objects) == 2 and all("placed" in o for o in objects), objects
    page.wait_for_function(
        "() => document.querySelectorAll('#previews img').length >= 3 && "
        "[...document.querySelectorAll('#previews img')].every(i => i.naturalWidth > 0)"
    )


def _viewer(page, client, job: dict) -> None:
    page.wait_for_selector("#viewer-box[data-state=ready]", timeout=60_000)
    page.locator("#viewer").scroll_into_view_if_needed()
    shot(page, "3-job")
    page.locator("#viewer-box").screenshot(path=str(ARTIFACTS / "4-viewer.png"))
    everything = canvas_pixels(page)
    assert everything.std() > 5, "the viewer drew a flat image"
    # The splats shown are exactly the background rows of scene.ply (a byte range of it; the
    # objects are the GLB's meshes), and the job has no second copy of them.
    rows = client.get(f"/v1/jobs/{job['id']}/files/transforms.json").json()["scene_ply"]["background"]
    assert rows[1] > 0 and page.evaluate("() => window.pano3dViewer.splatCount") == rows[1]
    assert "background.ply" not in [o["name"] for o in client.get(f"/v1/jobs/{job['id']}").json()["outputs"]]
    page.uncheck("#show-room")
    page.uncheck("#show-splats")
    objects = canvas_pixels(page)
    page.uncheck("#show-objects")
    empty = canvas_pixels(page)
    assert np.abs(empty - CLEAR).max() <= 2, "with everything hidden the canvas is not blank"
    drawn = np.abs(objects - CLEAR).sum(axis=2) > 30
    assert drawn.mean() > 0.01, f"objects cover {drawn.mean():.2%} of the canvas"
    page.check("#show-objects")
    # Click well inside drawn pixels (their 9 x 9 neighbourhood is drawn too), so that a pixel of
    # antialiased edge or a layout shift of a few pixels cannot miss; up to five such pixels are tried.
    inner = drawn.copy()
    for dy in range(-4, 5):
        for dx in range(-4, 5):
            inner &= np.roll(np.roll(drawn, dy, axis=0), dx, axis=1)
    ys, xs = np.nonzero(inner if inner.any() else drawn)
    said = []
    for k in np.linspace(0, len(ys) - 1, 7)[1:-1].astype(int):
        page.evaluate("() => document.getElementById('picked').replaceChildren()")
        canvas = page.locator("#viewer canvas").bounding_box()
        scale = canvas["width"] / objects.shape[1]
        page.mouse.click(canvas["x"] + xs[k] * scale, canvas["y"] + ys[k] * scale)
        page.wait_for_function("() => document.getElementById('picked').textContent.trim() !== ''")
        said.append(page.locator("#picked").text_content())
        if page.locator("#picked [data-field=label]").count():
            break
    assert page.locator("#picked [data-field=label]").count(), f"no click on a drawn pixel picked an object: {said}"
    label = page.locator("#picked [data-field=label] span").text_content()
    name = page.locator("#picked [data-field=name] span").text_content()
    assert label in ("bed", "nightstand") and name in ("bed_0", "nightstand_0"), (label, name)
    assert page.locator("#picked [data-field=asset] span").text_content().startswith("library:")
    page.check("#show-room")
    page.check("#show-splats")


def _docs(context, server: str) -> None:
    docs = context.new_page()
    docs.goto(server + "/docs")
    docs.get_by_text("/v1/jobs/{job_id}", exact=True).first.wait_for(timeout=30_000)
    shot(docs, "5-docs")
    docs.goto(server + "/redoc")
    docs.get_by_text("Submit a panorama", exact=False).first.wait_for(state="attached", timeout=30_000)
    docs.close()


def _delete(page, client, settings, job: dict) -> None:
    folder = settings.storage_dir / "jobs" / job["id"]
    assert folder.is_dir()
    page.once("dialog", lambda d: d.accept())
    page.click("#delete")
    page.wait_for_selector("#title[data-status=deleted]")
    shot(page, "6-deleted")
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert not folder.exists()
