"""End to end: a synthetic room through every stage, checkpoints, resume, isolation."""

import json
import shutil

import numpy as np
import pytest
import trimesh

from pipeline.cli import main
from pipeline.config import PipelineConfig
from pipeline.io import load_inputs
from pipeline.metrics import OrientedBox, box_iou, oriented_box_of_mesh
from pipeline.registry import STAGES
from pipeline.runner import Pipeline


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    out = tmp_path_factory.mktemp("room") / "scene"
    assert main(["synth", "--seed", "11", "--size", "256", "--objects", "5", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def composed(room, tmp_path_factory):
    out = tmp_path_factory.mktemp("composed")
    inputs = load_inputs(str(room))
    events = []
    result = Pipeline(PipelineConfig()).run(inputs, out / "work", progress=events.append, out_dir=out / "out")
    return room, out, result, events


def test_every_output_file_exists(composed):
    _, out, result, _ = composed
    names = set(result.outputs)
    for must in (
        "scene.glb",
        "scene.ply",
        "transforms.json",
        "preview/overlay.png",
        "preview/render_panorama.png",
        "preview/topdown.png",
    ):
        assert must in names, must
    for o in result.placed:
        assert f"objects/{o.name}.glb" in names and f"objects/{o.name}.ply" not in names  # in scene.ply
    for path in result.outputs.values():
        assert (out / "out").resolve() in __import__("pathlib").Path(path).resolve().parents


def test_glb_nodes_match_objects(composed):
    _, _, result, _ = composed
    scene = trimesh.load(result.outputs["scene.glb"], force="scene")
    names = {n for n in scene.graph.nodes_geometry}
    for o in result.placed:
        assert o.name in names


def test_default_pipeline_with_given_depth_overlaps_ground_truth(composed):
    # defaults: render-compare + C2F + contact physics; the depth is the scene's own file
    room, _, result, _ = composed
    gt = json.loads((room / "gt.json").read_text())
    by_name = {o.name: o for o in result.objects}
    ious = []
    for inst in gt["instances"]:
        o = by_name.get(inst["name"])  # None: skipped by input validation (tiny mask) - counts 0
        b = inst["box"]
        g = OrientedBox(np.array(b["centre"]), np.array(b["extents"]), b["yaw"])
        placed = o is not None and o.status == "placed"
        ious.append(box_iou(oriented_box_of_mesh(o.asset.mesh, o.T), g) if placed else 0.0)
    mean = float(np.mean(ious))
    print(f"default pipeline + given depth: mean IoU-B {mean:.3f} over {len(ious)} objects")
    assert mean > 0.5


def test_progress_is_monotonic_and_complete(composed):
    _, _, _, events = composed
    fractions = [e.fraction for e in events]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    for stage in STAGES:
        statuses = [e.status for e in events if e.stage == stage]
        assert statuses[0] == "started" and statuses[-1] == "finished", (stage, statuses)


def test_resume_after_interruption_gives_the_same_outputs(composed, tmp_path):
    room, _, first, _ = composed
    inputs = load_inputs(str(room))
    work = tmp_path / "work"

    def interrupt(e):
        if e.stage == "align" and e.status == "progress" and e.index == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Pipeline().run(inputs, work, progress=interrupt, out_dir=tmp_path / "out")
    events = []
    second = Pipeline().run(inputs, work, progress=events.append, out_dir=tmp_path / "out")
    skipped = [e.stage for e in events if e.status == "skipped"]
    assert skipped == list(STAGES[: STAGES.index("align")])
    assert "align" in [e.stage for e in events if e.status == "started"]
    a = json.loads(open(first.outputs["transforms.json"]).read())
    b = json.loads(open(second.outputs["transforms.json"]).read())
    assert [o["name"] for o in a["objects"]] == [o["name"] for o in b["objects"]]
    for oa, ob in zip(a["objects"], b["objects"]):
        assert oa["status"] == ob["status"]
        if oa["status"] == "placed":
            assert np.allclose(oa["T_world"], ob["T_world"], atol=1e-9)
    # a third run restores everything and writes nothing new
    events = []
    Pipeline().run(inputs, work, progress=events.append, out_dir=tmp_path / "out")
    assert all(e.status == "skipped" for e in events)


def test_checkpoints_store_the_background_once_and_restore_it_shared(composed):
    room, out, first, _ = composed
    work = out / "work"
    background = (work / "background" / "output.pkl").stat().st_size
    for stage in ("compose", "export"):  # their SceneResult refers to the background stage's
        assert (work / stage / "output.pkl").stat().st_size < 0.05 * background, stage
    events = []
    state, _ = Pipeline().run_stages(load_inputs(str(room)), work, events.append, out_dir=out / "out")
    assert all(e.status == "skipped" for e in events)
    assert state.result.background is state.background
    for field in ("means", "quats", "sh_dc"):
        assert np.array_equal(getattr(state.background.gaussians, field), getattr(first.background.gaussians, field))


def test_one_failing_object_does_not_stop_the_scene(room, tmp_path):
    broken = tmp_path / "scene"
    shutil.copytree(room, broken)
    masks = sorted((broken / "masks" / "pano").glob("*.png"))
    masks[0].rename(masks[0].with_name("zzzunknownthing_0.png"))
    out = tmp_path / "out"
    # library-label fails objects whose label has no asset (the appearance generator would still find one)
    assert main(["compose", str(broken), "-o", str(out), "--quiet", "--set", "generate.backend=library-label"]) == 0
    tf = json.loads((out / "transforms.json").read_text())
    status = {o["name"]: o for o in tf["objects"]}
    assert status["zzzunknownthing_0"]["status"] == "failed"
    assert "zzzunknownthing" in status["zzzunknownthing_0"]["error"]
    assert sum(o["status"] == "placed" for o in tf["objects"]) == len(tf["objects"]) - 1 >= 2


def test_compose_cli_bad_input_is_one_line(tmp_path, capsys):
    (tmp_path / "notapano.png").write_bytes(b"hello")
    assert main(["compose", str(tmp_path / "notapano.png"), "-o", str(tmp_path / "o"), "--masks", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pano3d: error:")
    assert main(["compose", str(tmp_path), "-o", str(tmp_path / "o"), "--set", "align.nope=1"]) == 1
    assert "align.nope" in capsys.readouterr().err


def test_given_depth_without_a_camera_height_measures_it_for_the_crops(room, tmp_path):
    # A user's panorama with a depth file but no camera height: the floor in the depth
    # gives it before the crops and the generator need it (not the 1.6 m default).
    import dataclasses

    inputs = load_inputs(str(room))
    truth = inputs.camera_height
    assert truth is not None and abs(truth - 1.6) > 0.03
    inputs = dataclasses.replace(inputs, camera_height=None)
    state, _ = Pipeline(PipelineConfig()).run_stages(inputs, tmp_path / "work", until="crops")
    assert state.depth_source == "given"
    assert state.camera_height == pytest.approx(truth, abs=0.03)
    view = next(iter(state.crops.values()))
    assert view.camera_height == state.camera_height
