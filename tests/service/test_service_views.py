"""Two panoramas of one room through the real service (issue 24): a scene zip with
panoramas/<view>.png and masks/<view>/, and repeated panorama fields with box prompts
and poses keyed by view; each is one scene with one object per instance and the views'
poses in transforms.json. Mismatched views are 422s that name the fields."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from service_helpers import FAST, assert_error, scene_zip, wait_job

from pipeline.cli import main


@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pair") / "room"
    assert main(["synth", "--seed", "3", "--size", "128", "--views", "2", "--out", str(out)]) == 0
    return out


def _members(pair: Path) -> dict[str, bytes]:
    """A user's scene folder: panoramas, masks, depth and poses (no ground truth)."""
    keep = [*pair.glob("panoramas/*.png"), *pair.glob("masks/*/*.png"), *pair.glob("depth/*.npy"), pair / "poses.json"]
    return {f"room/{p.relative_to(pair).as_posix()}": p.read_bytes() for p in keep}


def _boxes(pair: Path) -> dict[str, dict[str, list[int]]]:
    """Box prompts per view: each mask's bounds (masks that cross the seam left out)."""
    out: dict[str, dict[str, list[int]]] = {}
    for view in ("view_0", "view_1"):
        out[view] = {}
        for p in sorted((pair / "masks" / view).glob("*.png")):
            m = np.asarray(Image.open(p)) > 127
            ys, xs = np.nonzero(m)
            if len(xs) >= 64 and xs.max() - xs.min() < m.shape[1] // 2:
                out[view][p.stem] = [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1]
    return out


def _panoramas(pair: Path) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("panorama", (p.name, p.read_bytes(), "image/png")) for p in sorted(pair.glob("panoramas/*.png"))]


def _scene(client, job: dict) -> tuple[dict, dict]:
    final = wait_job(client, job["id"])
    assert final["status"] == "succeeded", final.get("error")
    r = client.get(f"/v1/jobs/{job['id']}/files/transforms.json")
    assert r.status_code == 200
    return final, r.json()


def _one_object_per_instance(final: dict, doc: dict) -> None:
    names = [o["name"] for o in doc["objects"]]
    assert len(names) == len(set(names)) == len(final["objects"])
    assert set(names) == set(doc["views"]["objects"])
    assert any(v["views"] == ["view_0", "view_1"] for v in doc["views"]["objects"].values())
    assert all(any(s["stage"] == "fuse" for s in o["stages"]) for o in doc["objects"] if o["status"] == "placed")


def test_a_two_view_scene_zip(client, pair):
    r = client.post(
        "/v1/jobs",
        files={"scene": ("room.zip", scene_zip(_members(pair)), "application/zip")},
        data={"options": json.dumps(FAST)},
    )
    assert r.status_code == 202, r.text
    final, doc = _scene(client, r.json())
    _one_object_per_instance(final, doc)
    poses = json.loads((pair / "poses.json").read_text())
    assert doc["views"]["poses"] == "poses.json"
    assert [v["name"] for v in doc["views"]["views"]] == ["view_0", "view_1"]
    for v in doc["views"]["views"]:
        assert np.allclose(v["c2w"], poses[v["name"]], atol=1e-6)


def test_a_two_view_scene_zip_with_box_prompts(client, pair):
    # A user's folder with boxes.json keyed by view instead of masks.
    members = {k: v for k, v in _members(pair).items() if "/masks/" not in k}
    members["room/boxes.json"] = json.dumps(_boxes(pair)).encode()
    r = client.post(
        "/v1/jobs",
        files={"scene": ("room.zip", scene_zip(members), "application/zip")},
        data={"options": json.dumps(FAST)},
    )
    assert r.status_code == 202, r.text
    final, doc = _scene(client, r.json())
    _one_object_per_instance(final, doc)
    assert {o["name"] for o in doc["objects"]} <= set(_boxes(pair)["view_0"]) | set(_boxes(pair)["view_1"])


def test_repeated_panoramas_with_boxes_and_poses_per_view(client, pair):
    poses = json.loads((pair / "poses.json").read_text())
    r = client.post(
        "/v1/jobs",
        files=_panoramas(pair),
        data={"boxes": json.dumps(_boxes(pair)), "poses": json.dumps(poses), "options": json.dumps(FAST)},
    )
    assert r.status_code == 202, r.text
    final, doc = _scene(client, r.json())
    _one_object_per_instance(final, doc)
    assert [v["panorama"] for v in doc["views"]["views"]] == ["view_0.png", "view_1.png"]
    for v in doc["views"]["views"]:
        assert np.allclose(v["c2w"], poses[v["name"]], atol=1e-6)


def test_mismatched_views_are_named(client, pair):
    boxes = _boxes(pair)
    panoramas = _panoramas(pair)

    def post(files, **data):
        return client.post("/v1/jobs", files=files, data={k: json.dumps(v) for k, v in data.items()})

    renamed = {"view_0": boxes["view_0"], "view_2": boxes["view_1"]}
    message = assert_error(post(panoramas, boxes=renamed), 422, "invalid_request", "boxes", "view_2", "view_1")
    assert "panorama" in message
    assert_error(post(panoramas, boxes=boxes["view_0"]), 422, "invalid_request", "keyed by view")
    assert_error(post(panoramas), 422, "invalid_request", "boxes keyed by view")
    mask = next((pair / "masks" / "view_0").glob("*.png"))
    with_masks = panoramas + [("masks", (mask.name, mask.read_bytes(), "image/png"))]
    assert_error(post(with_masks, boxes=boxes), 422, "invalid_request", "masks", "boxes")
    twice = [panoramas[0], ("panorama", ("view_0.png", panoramas[1][1][1], "image/png"))]
    assert_error(post(twice, boxes=boxes), 422, "invalid_request", "view name 'view_0'")
    poses = json.loads((pair / "poses.json").read_text())
    assert_error(post(panoramas, boxes=boxes, poses={"view_0": poses["view_0"]}), 422, "invalid_request", "poses")
    bad = {**poses, "view_1": [[1, 0, 0]]}
    assert_error(post(panoramas, boxes=boxes, poses=bad), 422, "invalid_request", "poses of view 'view_1'")
    assert_error(post(panoramas[:1], boxes=boxes["view_0"], poses=poses), 422, "invalid_request", "poses")
    members = _members(pair)
    unmasked = {k: v for k, v in members.items() if "/masks/" not in k}
    flat = {**unmasked, "room/boxes.json": json.dumps(boxes["view_0"]).encode()}
    r = client.post("/v1/jobs", files={"scene": ("room.zip", scene_zip(flat), "application/zip")})
    assert_error(r, 422, "invalid_request", "boxes.json", "keyed by view")
    elsewhere = {**unmasked, "room/boxes.json": json.dumps({"view_0": boxes["view_0"], "view_7": {}}).encode()}
    r = client.post("/v1/jobs", files={"scene": ("room.zip", scene_zip(elsewhere), "application/zip")})
    assert_error(r, 422, "invalid_request", "boxes.json", "view_7")
    stray = {k.replace("masks/view_1/", "masks/view_9/"): v for k, v in members.items()}
    r = client.post("/v1/jobs", files={"scene": ("room.zip", scene_zip(stray), "application/zip")})
    assert_error(r, 422, "invalid_request", "masks/view_9/", "panoramas/view_9")
