"""`pano3d synth --views N`: one room from several level cameras."""

from __future__ import annotations

import filecmp
import json
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from pipeline.cli import main
from pipeline.geometry.equirect import direction_to_pixel, pixel_grid_directions
from pipeline.synth.views import OBJECT_CLEARANCE, WALL_CLEARANCE


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


@pytest.fixture(scope="module")
def two_views(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("views") / "room"
    assert main(["synth", "--seed", "3", "--size", "128", "--views", "2", "--out", str(out)]) == 0
    return out


def test_one_view_is_the_single_view_folder(tmp_path):
    plain, one = tmp_path / "plain", tmp_path / "one"
    assert main(["synth", "--seed", "5", "--size", "128", "--out", str(plain)]) == 0
    assert main(["synth", "--seed", "5", "--size", "128", "--views", "1", "--out", str(one)]) == 0
    assert _tree(plain) == _tree(one)
    assert not (one / "poses.json").exists()
    assert "panoramas/pano.png" in _tree(one)
    match, mismatch, errors = filecmp.cmpfiles(plain, one, _tree(plain), shallow=False)
    assert not mismatch and not errors


def test_views_share_the_room_and_names(two_views):
    gt = json.loads((two_views / "gt.json").read_text())
    poses = json.loads((two_views / "poses.json").read_text())
    assert sorted(poses) == ["view_0", "view_1"] == sorted(gt["views"])
    assert np.allclose(poses["view_0"], np.eye(4))
    c2w = np.asarray(poses["view_1"])
    R = c2w[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.allclose(R[:, 2], [0, 0, 1], atol=1e-6)  # level
    h0, h1 = gt["camera_height"], gt["views"]["view_1"]["camera_height"]
    assert c2w[2, 3] == pytest.approx(h1 - h0, abs=1e-5) and 1.4 <= h1 <= 1.7
    centre = Point(c2w[:2, 3])
    room = Polygon(gt["room"]["polygon"])
    assert room.contains(centre) and room.exterior.distance(centre) >= WALL_CLEARANCE - 1e-6
    assert np.linalg.norm(c2w[:2, 3]) >= 0.5
    names = {i["name"] for i in gt["instances"]}
    seen = {p.stem for p in (two_views / "masks" / "view_1").iterdir()}
    assert seen and seen <= names
    assert {p.stem for p in (two_views / "masks" / "view_0").iterdir()} == names


def test_depth_of_view_0_reprojects_into_view_1(two_views):
    """A surface point view 0 sees lies, where view 1 sees it too, at view 1's depth."""
    poses = json.loads((two_views / "poses.json").read_text())
    d0, d1 = np.load(two_views / "depth" / "view_0.npy"), np.load(two_views / "depth" / "view_1.npy")
    H = d0.shape[0]
    X = (pixel_grid_directions(H) * d0[..., None]).reshape(-1, 3)
    w2c = np.linalg.inv(np.asarray(poses["view_1"]))
    Y = X @ w2c[:3, :3].T + w2c[:3, 3]
    r = np.linalg.norm(Y, axis=1)
    u, v = direction_to_pixel(Y / r[:, None], H)
    err = np.abs(d1[np.clip(v.astype(int), 0, H - 1), np.clip(u.astype(int), 0, 2 * H - 1)] - r)
    assert float(np.median(err)) < 0.03  # occluded points are the minority
    assert float(d1.min()) > OBJECT_CLEARANCE - 0.01  # no camera inside or against furniture


def test_views_refuse_a_tilted_camera(tmp_path):
    assert main(["synth", "--views", "2", "--roll", "5", "--size", "64", "--out", str(tmp_path / "x")]) == 1
    assert main(["synth", "--views", "9", "--size", "64", "--out", str(tmp_path / "y")]) == 1
