"""A two-view synthetic room through `pano3d compose`: one fused object per instance,
the views and their poses in transforms.json, per-view previews (issue 24)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from pipeline.cli import main

SCHEMA = json.loads((Path(__file__).resolve().parents[1] / "docs" / "transforms.schema.json").read_text())


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    out = tmp_path_factory.mktemp("pair") / "room"
    assert main(["synth", "--seed", "3", "--size", "128", "--views", "2", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("work")


@pytest.fixture(scope="module")
def composed(pair, workdir, tmp_path_factory):
    out = tmp_path_factory.mktemp("composed")
    assert main(["compose", str(pair), "-o", str(out), "--workdir", str(workdir), "--quiet"]) == 0
    return out, json.loads((out / "transforms.json").read_text())


class _Checkpoint(pickle.Unpickler):
    """A stage checkpoint's own output; its references to earlier stages' outputs read as None."""

    def persistent_load(self, pid):
        return None


def _names(folder):
    return {p.stem for p in folder.glob("*.png")}


def test_one_object_per_instance(pair, composed):
    out, doc = composed
    jsonschema.validate(doc, SCHEMA)
    names = [o["name"] for o in doc["objects"]]
    assert len(names) == len(set(names))
    seen = doc["views"]["objects"]
    view0, view1 = _names(pair / "masks" / "view_0"), _names(pair / "masks" / "view_1")
    # every instance kept by some view's input validation is one object
    assert set(names) == set(seen) and set(names) <= view0 | view1
    for o in doc["objects"]:
        assert o["status"] == "placed" and any(s["stage"] == "fuse" for s in o["stages"])
        assert seen[o["name"]]["asset_view"] in seen[o["name"]]["views"]
    both = [n for n, s in seen.items() if s["views"] == ["view_0", "view_1"]]
    assert both, "some instance is seen by both views"
    fuse = {o["name"]: next(s for s in o["stages"] if s["stage"] == "fuse") for o in doc["objects"]}
    assert all(fuse[n]["score"]["views"] == 2 for n in both)
    # the room of seed 3 at 128 px: an instance too small in the reference view is placed from the other
    assert any(s["views"] == ["view_1"] for s in seen.values())
    assert (out / "preview" / "views" / "view_1" / "overlay.png").is_file()
    assert (out / "preview" / "views" / "view_1" / "render_panorama.png").is_file()
    assert not (out / "preview" / "views" / "view_0").exists()  # the reference's previews are preview/'s own


def test_each_asset_is_generated_once(composed, workdir):
    _, doc = composed
    made: dict[str, list[str]] = {}
    for view in ("view_0", "view_1"):
        with open(workdir / view / "generate" / "output.pkl", "rb") as f:
            generated = _Checkpoint(f).load()["candidates"]  # the instances this view's generate stage made
        for name in generated:
            made.setdefault(name, []).append(view)
    seen = doc["views"]["objects"]
    assert any(len(s["views"]) == 2 for s in seen.values())
    # once per instance, in the view whose asset the fused object has
    assert made == {name: [s["asset_view"]] for name, s in seen.items()}
    with open(workdir / "view_1" / "align" / "output.pkl", "rb") as f:
        aligned = _Checkpoint(f).load()["objects"]
    given = [n for n, s in seen.items() if s["asset_view"] == "view_0" and "view_1" in s["views"]]
    assert given, "view 1 aligns some instance with view 0's asset"
    assert all(aligned[n].asset is not None and aligned[n].T is not None for n in given)


def test_views_and_poses_recorded(pair, composed):
    _, doc = composed
    poses = json.loads((pair / "poses.json").read_text())
    gt = json.loads((pair / "gt.json").read_text())
    views = doc["views"]
    assert views["reference"] == "view_0" and views["poses"] == "poses.json"
    assert views["scale"] == {"source": "poses.json"}
    assert [v["name"] for v in views["views"]] == ["view_0", "view_1"]
    for v in views["views"]:
        # heights from gt.json: the floor-levelled pose is poses.json's own
        assert np.allclose(v["c2w"], poses[v["name"]], atol=1e-6)
        assert v["registration"] is None
    assert views["views"][1]["camera_height"] == pytest.approx(gt["views"]["view_1"]["camera_height"])
    assert doc["layout"]["source"].startswith("merged:")


def test_one_panorama_flags_refused_for_a_multi_view_folder(pair, tmp_path, capsys):
    assert main(["compose", str(pair), "-o", str(tmp_path / "o"), "--masks", str(pair / "masks" / "view_0")]) == 1
    err = capsys.readouterr().err
    assert "--masks" in err and "masks/<view>/" in err


def test_a_view_without_masks_is_named(pair, tmp_path, capsys):
    import shutil

    scene = tmp_path / "scene"
    shutil.copytree(pair, scene)
    shutil.rmtree(scene / "masks" / "view_1")
    assert main(["compose", str(scene), "-o", str(tmp_path / "o"), "--quiet"]) == 1
    assert "view 'view_1' has neither masks/view_1/" in capsys.readouterr().err


def _run(name: str, pose: np.ndarray, polygon: np.ndarray, means: np.ndarray):
    from pipeline.geometry.gaussians import Gaussians
    from pipeline.multiview.compose import ViewRun
    from pipeline.multiview.views import ViewFiles
    from pipeline.scene import Background, Layout, Panorama, SceneInputs
    from pipeline.stages.base import PipelineState

    n = len(means)
    g = Gaussians(
        means, np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)), np.zeros(n), np.zeros((n, 3)), np.zeros((n, 0, 3))
    )
    inputs = SceneInputs(Panorama(np.zeros((8, 16, 3), np.uint8), name), [])
    state = PipelineState(
        inputs=inputs, background=Background(layout=Layout(1.6, 2.6, polygon, "estimate"), gaussians=g)
    )
    return ViewRun(ViewFiles(name, Path(f"{name}.png"), None, None, None), pose, inputs, state)


def test_one_room_from_two_views():
    """The floor polygons' union in the reference frame; each Gaussian kept from the view
    whose camera is nearest to it."""
    from shapely.geometry import Polygon

    from pipeline.config import PipelineConfig
    from pipeline.multiview.compose import merge_backgrounds

    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    pose = np.eye(4)
    pose[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # turned 90 degrees, 1.5 m along +x
    pose[0, 3] = 1.5
    points = np.array([[0.2, 0.0, 0.0], [1.4, 0.0, 0.0]])  # in each view's own frame
    runs = [_run("a", np.eye(4), square, points), _run("b", pose, square, points)]
    background, warnings = merge_backgrounds(runs, PipelineConfig())
    assert warnings == []
    merged = Polygon(background.layout.polygon)
    assert merged.area == pytest.approx(4.0 + 4.0 - 0.5 * 2.0)  # two 2 x 2 squares overlapping by 0.5 x 2
    assert merged.exterior.is_ccw and background.layout.source == "merged:estimate"
    # a: (0.2, 0) is a's (kept), (1.4, 0) is nearer b's camera (dropped); b: (1.5, 0.2) kept,
    # (1.5, 1.4) is nearer b than a too (kept)
    kept = sorted(map(tuple, np.round(background.gaussians.means, 6)))
    assert kept == [(0.2, 0.0, 0.0), (1.5, 0.2, 0.0), (1.5, 1.4, 0.0)]
    apart = pose.copy()
    apart[0, 3] = 10.0
    _, warnings = merge_backgrounds([runs[0], _run("b", apart, square, points)], PipelineConfig())
    assert warnings and "do not overlap" in warnings[0]
