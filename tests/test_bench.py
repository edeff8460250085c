"""`pano3d bench` and the pseudo-geometry optimiser (issue 11), on real rendered rooms."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from pipeline.align.pseudo_geometry import fit_to_depth, fit_to_mesh
from pipeline.assets import AssetLibrary
from pipeline.cli import main
from pipeline.errors import Pano3DError
from pipeline.eval.benchmark import METRICS, PSEUDO, parse_method
from pipeline.geometry.transforms import affine_from_rts, decompose_affine, yaw_matrix

# A user-defined method (a cheaper render-compare) next to a built-in one.
QUICK = "quick=align.backend=render-compare,align.iterations=4,align.yaws=4,refine.backend=none"
METHODS = ["icp", QUICK]


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    """Two small seeded synthetic rooms (3 objects each)."""
    out = tmp_path_factory.mktemp("bench_rooms")
    assert main(["synth", "--count", "2", "--seed", "11", "--objects", "3", "--jobs", "1", "--out", str(out)]) == 0
    return out


def _bench(rooms, out, *extra, methods=METHODS) -> dict:
    assert main(["bench", "--scenes", str(rooms), "--methods", *methods, "--out", str(out), "--quiet", *extra]) == 0
    return json.loads(out.read_text())


def _without_seconds(x):
    """The results with every timing and machine reading removed."""
    if isinstance(x, dict):
        return {
            k: _without_seconds(v)
            for k, v in x.items()
            if "seconds" not in k and k not in ("date", "load_average", "jobs", "path")
        }
    if isinstance(x, list):
        return [_without_seconds(v) for v in x]
    return x


def test_tiny_bench_has_every_field_and_is_reproducible(rooms, tmp_path):
    first = _bench(rooms, tmp_path / "a.json", "--markdown", str(tmp_path / "a.md"), "--plots", str(tmp_path / "p"))
    assert first["meta"]["scenes"] == 2 and first["meta"]["failed_scenes"] == 0
    assert first["meta"]["depth"] == "gt" and first["meta"]["generator"] == "oracle"
    assert list(first["methods"]) == ["icp", "quick"]
    for name, m in first["methods"].items():
        for key in (
            *METRICS,
            "objects",
            "failed_objects",
            "scenes",
            "failed_scenes",
            "seconds_per_object",
            "total_seconds_per_object",
            "seconds_per_scene",
        ):
            assert m[key] is not None, (name, key)
        assert m["objects"] == 6
        assert {"depth", "crops", "generate", "align", "refine", "physics"} <= set(m["seconds_per_object"])
        assert 0.0 < m["iou_b"] <= 1.0 and 0.0 < m["f_score_o"] <= 1.0 and m["cd_o"] > 0.0
    for scene in first["scenes"]:
        assert scene["status"] == "ok"
        for r in scene["methods"].values():
            assert set(r["metrics"]) == {*METRICS, "n_objects", "n_failed"}
            assert {"align", "physics"} <= set(r["seconds"])
            for o in r["objects"]:
                assert {
                    "name",
                    "label",
                    "gt_asset",
                    "source",
                    "status",
                    "cd",
                    "f_score",
                    "precision",
                    "recall",
                    "iou_b",
                    "T",
                    "distance_m",
                    "occluded_fraction",
                    "seconds",
                } <= set(o)
                assert o["source"].startswith("oracle:") and np.asarray(o["T"]).shape == (4, 4)
    # the oracle's perfect shape (up to its stretch) is placed far better by render-compare than by ICP
    assert first["methods"]["quick"]["iou_b"] > first["methods"]["icp"]["iou_b"]

    table = (tmp_path / "a.md").read_text()
    assert "| Method | CD-S" in table and "| icp |" in table and "| quick |" in table and "| align |" in table
    for png in ("iou_b_per_scene.png", "iou_b_vs_distance.png", "iou_b_vs_occluded.png"):
        assert (tmp_path / "p" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # same rooms and settings, now in two processes: identical results but for the timings
    second = _bench(rooms, tmp_path / "b.json", "--jobs", "2")
    assert _without_seconds(second) == _without_seconds(first)


def test_floor_prior_rows_measure_the_camera_height_from_the_image(rooms, tmp_path):
    from pipeline.eval.benchmark import BenchSettings, parse_method, run_scene

    assert BenchSettings(depth="gt").camera_height == "gt.json"
    scene = sorted(p for p in rooms.iterdir() if p.is_dir())[0]
    quick = [parse_method(QUICK)]
    hidden = run_scene(scene, quick, BenchSettings(depth="floor-prior"))["methods"]["quick"]
    given = run_scene(scene, quick, BenchSettings(depth="floor-prior", overrides=(f"camera_height={_height(scene)}",)))
    # the same method with gt.json's height given places the objects elsewhere: the rows did not use it
    placed = [o["T"] for o in hidden["objects"]]
    assert hidden["status"] == "ok" and placed != [o["T"] for o in given["methods"]["quick"]["objects"]]
    bench = ["--depth", "floor-prior", "--markdown", str(tmp_path / "f.md")]
    meta = _bench(rooms, tmp_path / "f.json", *bench, methods=[QUICK])["meta"]
    assert meta["camera_height"] == "image"
    assert "camera height from the image, gt.json's hidden" in (tmp_path / "f.md").read_text()


def _height(scene) -> float:
    return json.loads((scene / "gt.json").read_text())["camera_height"]


def test_a_failing_scene_is_recorded_and_the_others_scored(rooms, tmp_path):
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    shutil.copytree(rooms / "scene_0000", scenes / "scene_0000")
    broken = shutil.copytree(rooms / "scene_0001", scenes / "scene_0001")
    shutil.rmtree(broken / "depth")  # the gt depth stage raises inside the pipeline
    out = tmp_path / "r.json"
    assert main(["bench", "--scenes", str(scenes), "--methods", QUICK, "--out", str(out), "--quiet"]) == 0
    r = json.loads(out.read_text())
    by_name = {s["scene"]: s for s in r["scenes"]}
    assert by_name["scene_0001"]["status"] == "failed"
    assert "depth" in by_name["scene_0001"]["error"]
    assert by_name["scene_0001"]["methods"]["quick"]["status"] == "failed"
    assert by_name["scene_0000"]["status"] == "ok"
    assert r["meta"]["failed_scenes"] == 1
    quick = r["methods"]["quick"]
    assert quick["scenes"] == 1 and quick["failed_scenes"] == 1 and quick["objects"] == 3 and quick["iou_b"] > 0


def test_every_scene_failing_is_an_error_exit(rooms, tmp_path):
    broken = shutil.copytree(rooms / "scene_0000", tmp_path / "scenes" / "scene_0000")
    (broken / "gt.json").write_text("{not json")
    (tmp_path / "scenes" / "other").mkdir()  # no gt.json: not a scene, ignored
    assert (
        main(
            [
                "bench",
                "--scenes",
                str(tmp_path / "scenes"),
                "--methods",
                "icp",
                "--out",
                str(tmp_path / "r.json"),
                "--quiet",
            ]
        )
        == 1
    )
    r = json.loads((tmp_path / "r.json").read_text())
    assert [s["scene"] for s in r["scenes"]] == ["scene_0000"] and r["scenes"][0]["status"] == "failed"


def test_method_specs(tmp_path, capsys):
    assert parse_method("icp").overrides == ("align.backend=icp", "refine.backend=none")
    assert parse_method("mine=opt").overrides == ("align.backend=opt", "refine.backend=none")
    assert parse_method("x=align.yaws=4,refine.backend=none").overrides == ("align.yaws=4", "refine.backend=none")
    assert parse_method(PSEUDO).is_pseudo
    cfg = tmp_path / "m.yaml"
    cfg.write_text("align:\n  backend: opt\n")
    assert parse_method(f"file={cfg}").config_file == str(cfg)
    for bad in ("nonsense", "=icp", "x=missing.yaml", "x=notakeyvalue"):
        with pytest.raises(Pano3DError):
            parse_method(bad)
    # a bad override fails before any scene runs, with the config's own message
    assert (
        main(["bench", "--scenes", str(tmp_path), "--methods", "x=align.nope=1", "--out", str(tmp_path / "r.json")])
        == 1
    )
    assert "align.nope" in capsys.readouterr().err


def test_pseudo_geometry_recovers_a_known_anisotropic_placement_from_wrong_starts(one_torch_thread):
    lib = AssetLibrary.default()
    rng = np.random.default_rng(5)
    for asset_id in ("chair", "desk"):
        mesh = lib.load(asset_id)
        yaw = rng.uniform(-math.pi, math.pi)
        scale = rng.uniform(0.6, 1.8, size=3)
        T = affine_from_rts(yaw_matrix(yaw), rng.uniform(-3, 3, size=3), scale)
        truth = mesh.copy()
        truth.apply_transform(T)
        # every start at least 20 deg off the true yaw, with the scales that start implies
        starts = [yaw + math.radians(20 + 45 * k) for k in range(8)]
        fit = fit_to_mesh(mesh, truth, yaws=starts)
        R, t, s = decompose_affine(fit.T)
        yaw_err = abs(math.degrees(math.remainder(math.atan2(R[1, 0], R[0, 0]) - yaw, 2 * math.pi)))
        assert yaw_err < 1.0, (asset_id, yaw_err)
        assert np.linalg.norm(t - T[:3, 3]) < 0.01, asset_id
        assert np.max(np.abs(s / scale - 1)) < 0.01, (asset_id, s, scale)


@pytest.fixture
def one_torch_thread():
    """Two torch threads on a shared 2-core machine wait on each other (10x slower here)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_pseudo_geometry_with_rgbd_places_the_object_near_its_depth(tmp_path, one_torch_thread):
    from pipeline.config import PipelineConfig
    from pipeline.stages.align import Targets
    from tests.align_helpers import placed_on_floor, render_inputs, run_stages

    T = placed_on_floor("sideTable", 30.0, 2.2, 40.0)
    inputs = render_inputs([("table_0", "sideTable", T)])
    config = PipelineConfig()
    state = run_stages(
        inputs, config, {"depth": "given", "crops": "perspective"}, tmp_path, assets={"table_0": "sideTable"}
    )
    obj = state.objects["table_0"]
    target = Targets(state, config.align.resolution, config.align.samples, 0, library=AssetLibrary.default())(obj)
    fit = fit_to_depth(obj.asset.mesh, target, starts=4, iterations=40)
    assert np.linalg.norm(fit.T[:3, 3] - T[:3, 3]) < 0.05
    _, _, s = decompose_affine(fit.T)
    _, _, s_true = decompose_affine(T)
    assert np.all(np.abs(s / s_true - 1) < 0.1)


def test_a_rerun_keeps_finished_scenes_and_fresh_runs_them_again(rooms, tmp_path, capsys):
    args = ["bench", "--scenes", str(rooms), "--methods", QUICK, "--limit", "1", "--out", str(tmp_path / "r.json")]
    assert main(args) == 0
    first = json.loads((tmp_path / "r.json").read_text())
    assert (tmp_path / "r.json.parts" / "scene_0000.json").is_file()
    capsys.readouterr()
    assert main(args) == 0  # nothing to run: the saved scene, seconds and all
    assert "kept from the earlier run" in capsys.readouterr().err
    assert json.loads((tmp_path / "r.json").read_text())["scenes"] == first["scenes"]
    # other settings are another run: nothing kept
    assert main([*args, "--depth", "given"]) == 0
    assert "kept from the earlier run" not in capsys.readouterr().err
    assert main([*args, "--fresh"]) == 0
    assert "kept from the earlier run" not in capsys.readouterr().err
