"""The scale of registered views without metric input, from the fused objects' sizes
(pipeline/multiview/scale.py), and the scaling of a view's run (issue 24)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.geometry.gaussians import Gaussians
from pipeline.multiview.compose import ViewRun, scaled_run
from pipeline.multiview.scale import heights_sigma, object_log_ratios, object_scale
from pipeline.priors.sizes import size_range
from pipeline.scene import Asset, Background, Layout, ObjectResult, SceneInputs
from pipeline.stages.base import PipelineState

LABELS = ("armchair", "sofa", "dining table", "toilet", "nightstand", "fridge")


def _placed(label: str, factor: float, yaw: float = 0.3, at=(2.0, 1.0, -1.2)) -> ObjectResult:
    """An object of `label` placed at `factor` times its typical size (a unit box scaled by T)."""
    r = size_range(label)
    size = r.typical if r is not None else np.array([0.5, 0.5, 0.5])
    box = Asset("test:unit-box", mesh=trimesh.creation.box((1, 1, 1)))
    obj = ObjectResult(label.replace(" ", "_") + "_0", label, asset=box)
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag(factor * size)
    T[:3, 3] = at
    obj.place("align", T)
    return obj


def test_objects_at_their_typical_size_change_nothing():
    ev = object_scale([_placed(label, 1.0) for label in LABELS], 0.06)
    assert ev.objects == len(LABELS)
    assert ev.factor == pytest.approx(1.0, abs=1e-9)


def test_objects_too_large_shrink_the_scene_as_far_as_the_evidence_weighs():
    objects = [_placed(label, 1.1) for label in LABELS]
    x, s = object_log_ratios(objects)
    assert np.allclose(x, math.log(1.1))
    ev = object_scale(objects, 0.06)
    w = np.sum(1 / s**2)
    assert ev.factor == pytest.approx(math.exp(-math.log(1.1) * w / (w + 1 / 0.06**2)))
    assert 1 / 1.1 < ev.factor < 1.0
    # heights known to 0.1 %: the objects hardly move them; heights known to nothing: the objects decide
    assert object_scale(objects, 0.001).factor == pytest.approx(1.0, abs=0.002)
    assert object_scale(objects, 10.0).factor == pytest.approx(1 / 1.1, rel=1e-3)


def test_an_outlier_and_unsized_objects_are_left_out():
    objects = [_placed(label, 1.1) for label in LABELS]
    odd = [_placed("dining chair", 3.0), _placed("zorblax", 1.5)]
    assert object_scale(objects + odd, 0.06) == object_scale(objects, 0.06)
    none = object_scale([_placed("zorblax", 1.5)], 0.06)
    assert none.factor == 1.0 and none.objects == 0 and none.objects_log_ratio is None


def test_heights_sigma_pools_the_views():
    one = heights_sigma([Layout(camera_height=1.5, ceiling_height=2.6)])
    two = heights_sigma([Layout(camera_height=1.5, ceiling_height=2.6), Layout(camera_height=1.4, ceiling_height=2.6)])
    assert 0.03 < two < one < 0.1  # the priors' posterior: a few per cent
    # without a ceiling only the camera-height prior speaks: wider
    assert heights_sigma([Layout(camera_height=1.5)]) > one


def test_a_scaled_run_looks_the_same_from_every_camera():
    rng = np.random.default_rng(0)
    n = 50
    gaussians = Gaussians(
        means=rng.normal(size=(n, 3)) + [2.0, 0.0, 0.0],
        log_scales=np.full((n, 3), math.log(0.02)),
        quats=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        opacity_logits=np.zeros(n),
        sh_dc=np.zeros((n, 3)),
        sh_rest=np.zeros((n, 0, 3)),
    )
    layout = Layout(camera_height=1.5, ceiling_height=2.6, polygon=np.array([[-2, -2], [3, -2], [3, 2], [-2, 2.0]]))
    mesh = trimesh.creation.box((4, 3, 2.6))
    obj = _placed("sofa", 1.0)
    state = PipelineState(
        inputs=SceneInputs(panorama=None, instances=[]),  # type: ignore[arg-type]
        camera_height=1.5,
        background=Background(layout=layout, gaussians=gaussians, mesh=mesh),
        objects={obj.name: obj},
    )
    pose = np.eye(4)
    pose[:3, 3] = [1.2, -0.4, 0.1]
    run = ViewRun(view=None, pose=pose, inputs=None, state=state)  # type: ignore[arg-type]
    f = 0.93
    out = scaled_run(run, f)
    assert np.allclose(out.pose[:3, 3], f * pose[:3, 3]) and np.allclose(out.pose[:3, :3], pose[:3, :3])
    assert out.state.camera_height == pytest.approx(f * 1.5)
    assert out.state.background.layout.camera_height == pytest.approx(f * 1.5)
    assert out.state.background.layout.ceiling_height == pytest.approx(f * 2.6)
    assert np.allclose(out.state.background.layout.polygon, f * layout.polygon)
    assert np.allclose(out.state.background.mesh.vertices, f * mesh.vertices)
    g = out.state.background.gaussians
    assert np.allclose(g.log_scales, gaussians.log_scales + math.log(f))

    def directions(points):
        return points / np.linalg.norm(points, axis=1, keepdims=True)

    # seen from this view's camera (its frame's origin), the room and the objects keep their directions
    assert np.allclose(directions(g.means), directions(gaussians.means))
    T, T2 = obj.T, out.state.objects[obj.name].T
    assert np.allclose(directions(T2[None, :3, 3]), directions(T[None, :3, 3]))
    assert np.allclose(T2[:3, :3], f * T[:3, :3])
    # and seen from the reference camera (the world origin) too: the view's room moved into the world
    world, world2 = gaussians.means @ pose[:3, :3].T + pose[:3, 3], g.means @ out.pose[:3, :3].T + out.pose[:3, 3]
    assert np.allclose(directions(world2), directions(world)) and np.allclose(world2, f * world)
    assert out.state.objects[obj.name].history[-1].stage == "scale"
    # the input run is left as it was
    assert run.state.camera_height == 1.5 and np.allclose(run.state.background.gaussians.means, gaussians.means)


def test_a_registered_pair_without_metric_input_takes_its_scale_from_heights_and_objects(tmp_path):
    """`pano3d compose` of a pair with no poses.json, no gt.json and no depth: registered,
    heights from the floor prior, and the fused objects' sizes correcting the scale; every
    length in transforms.json carries the one factor."""
    import json
    import shutil

    import jsonschema

    from pipeline.cli import main

    room = tmp_path / "room"
    assert main(["synth", "--seed", "3", "--views", "2", "--size", "384", "--objects", "4", "--out", str(room)]) == 0
    for name in ("poses.json", "gt.json"):
        (room / name).unlink()
    shutil.rmtree(room / "depth")
    out, work = tmp_path / "out", tmp_path / "work"
    # The scale's bookkeeping is tested, not the aligner: a short search will do.
    quick = ["--set", "align.iterations=8", "--set", "align.yaws=4", "--set", "export.previews=false"]
    assert main(["compose", str(room), "-o", str(out), "--workdir", str(work), *quick, "--quiet"]) == 0
    doc = json.loads((out / "transforms.json").read_text())
    schema = json.loads((Path(__file__).resolve().parents[1] / "docs" / "transforms.schema.json").read_text())
    jsonschema.validate(doc, schema)
    views, scale = doc["views"], doc["views"]["scale"]
    assert views["poses"] == "registered"
    assert scale["source"] == "camera heights (priors) + object sizes" and scale["objects"] >= 1
    f = scale["factor"]
    assert 0.7 < f < 1.3 and f != 1.0
    for v in views["views"]:  # the heights the floor prior measured, times the factor
        measured = json.loads((work / f"{v['name']}-height" / "depth" / "floor_prior.json").read_text())
        assert v["camera_height"] == pytest.approx(f * measured["camera_height"], rel=0.02)
    placed = [o for o in doc["objects"] if o["status"] == "placed"]
    assert placed
    for o in placed:  # the fused placement, then the same scaled by f about the reference camera
        stages = [s["stage"] for s in o["stages"]]
        k = stages.index("scale")
        assert stages[k - 1] == "fuse" and o["stages"][k]["score"]["factor"] == pytest.approx(f, abs=1e-5)
        before, after = np.asarray(o["stages"][k - 1]["T_world"]), np.asarray(o["stages"][k]["T_world"])
        assert np.allclose(after[:3], f * before[:3], atol=1e-4)
