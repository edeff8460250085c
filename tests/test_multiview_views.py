"""A multi-view scene folder: its views, heights and poses, given or registered from a
rendered synthetic pair (`pano3d synth --views 2`)."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.config import PipelineConfig
from pipeline.io import load_scene_folder
from pipeline.multiview.compose import shared_heights
from pipeline.multiview.views import load_poses, scan_views, view_height


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    out = tmp_path_factory.mktemp("pair") / "room"
    assert main(["synth", "--seed", "3", "--views", "2", "--size", "384", "--out", str(out)]) == 0
    return out


def test_views_and_given_poses(pair):
    folder = scan_views(pair)
    gt = json.loads((pair / "gt.json").read_text())
    assert folder.names == ["view_0", "view_1"]
    assert [v.camera_height for v in folder.views] == [gt["camera_height"], gt["views"]["view_1"]["camera_height"]]
    assert all(v.masks is not None and v.depth is not None and v.depth.suffix == ".npy" for v in folder.views)
    poses, reports = load_poses(folder)
    assert reports == {}
    assert np.allclose(poses["view_1"], json.loads((pair / "poses.json").read_text())["view_1"])
    # a run still composes the first view, and says what it leaves out
    got = load_scene_folder(pair)
    assert got.panorama.name == "view_0"
    assert any("view_0.png, alone" in w and "view_1.png not used" in w for w in got.warnings)


def test_views_without_poses_are_registered(pair, tmp_path):
    """No poses.json and no gt.json: heights measured on each view's depth, poses registered."""
    scene = tmp_path / "scene"
    shutil.copytree(pair, scene)
    (scene / "poses.json").unlink()
    (scene / "gt.json").unlink()
    gt = json.loads((pair / "gt.json").read_text())
    folder = scan_views(scene)
    assert all(v.camera_height is None for v in folder.views)
    measured = view_height(folder.views[1], (384, 768), PipelineConfig())
    assert measured == pytest.approx(gt["views"]["view_1"]["camera_height"], abs=0.01)
    true = np.asarray(json.loads((pair / "poses.json").read_text())["view_1"])
    poses, reports = load_poses(folder)
    est = poses["view_1"]
    rot = math.degrees(2 * math.asin(np.linalg.norm(est[:3, :3] - true[:3, :3]) / (2 * math.sqrt(2))))
    assert rot < 2.0
    assert np.linalg.norm(est[:3, 3] - true[:3, 3]) < 0.05
    report = reports["view_1"]
    assert report["inliers"] >= 40 and 0 < report["confidence"] <= 1
    assert report["scale_source"] in ("floor-sweep", "floor-points")


def test_registered_poses_and_measured_heights_share_one_scale(pair, tmp_path):
    """No height known to registration (no gt.json, no depth): it assumes the default for
    the reference and derives the other view's from the pose; the measured heights then
    scale poses and heights together, keeping the two views' height difference."""
    scene = tmp_path / "scene"
    shutil.copytree(pair, scene)
    for name in ("poses.json", "gt.json"):
        (scene / name).unlink()
    shutil.rmtree(scene / "depth")
    gt = json.loads((pair / "gt.json").read_text())
    true_h = {"view_0": gt["camera_height"], "view_1": gt["views"]["view_1"]["camera_height"]}
    assert abs(true_h["view_1"] - true_h["view_0"]) > 0.05  # the pair's cameras stand at different heights
    folder = scan_views(scene)
    config = PipelineConfig()
    poses, reports = load_poses(folder, config)
    # measured heights off by a common 4 %, as a floor prior's can be: the scene's one scale follows them
    found = {n: 1.04 * h for n, h in true_h.items()}
    heights, scaled = shared_heights(folder, poses, True, found, config)
    assert heights["view_1"] - heights["view_0"] == pytest.approx(
        1.04 * (true_h["view_1"] - true_h["view_0"]), abs=0.01
    )
    assert scaled["view_1"][2, 3] == pytest.approx(heights["view_1"] - heights["view_0"])
    true = np.asarray(json.loads((pair / "poses.json").read_text())["view_1"])
    assert np.linalg.norm(scaled["view_1"][:3, 3] - 1.04 * true[:3, 3]) < 0.05
