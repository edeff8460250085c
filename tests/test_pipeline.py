"""End to end: a synthetic room through every stage, checkpoints, resume, isolation."""

import json
import pickle
import shutil

import numpy as np
import pytest
import trimesh

from pipeline.cli import main
from pipeline.config import PipelineConfig
from pipeline.geometry.boxes import OrientedBox, box_iou, oriented_box_of_mesh
from pipeline.io import load_inputs
from pipeline.registry import STAGES
from pipeline.runner import Pipeline, _restore, _save
from pipeline.stages.base import PipelineState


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
    g = first.background.gaussians
    for field in ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest"):
        restored = getattr(state.background.gaussians, field)
        assert restored.dtype == getattr(g, field).dtype and np.array_equal(restored, getattr(g, field)), field
    # its arrays stored compressed: well under a plain pickle of the same background
    assert background < 0.8 * len(pickle.dumps(first.background, protocol=pickle.HIGHEST_PROTOCOL))


def test_checkpoint_arrays_come_back_bit_for_bit(tmp_path):
    rng = np.random.default_rng(0)
    floats = rng.normal(size=(300, 70)).astype(np.float32)
    floats[0, :3] = [np.nan, -0.0, np.inf]
    arrays = {
        "floats": floats,
        "fortran": np.asfortranarray(rng.normal(size=(200, 60))),
        "strided": rng.integers(-(2**40), 2**40, size=(400, 50))[::2, 1:],
        "mask": rng.random((512, 512)) > 0.7,
        "image": rng.integers(0, 256, size=(256, 256, 3), dtype=np.uint8),
        "small": np.arange(5.0),
    }
    delta = {"depth": arrays, "crops": {"again": arrays["floats"]}}
    _save(tmp_path, "f", delta, 0.0, {})
    back, _ = _restore(tmp_path, "f", PipelineState(inputs=None))
    for name, a in arrays.items():
        b = back["depth"][name]
        assert b.dtype == a.dtype and b.shape == a.shape and b.tobytes() == np.ascontiguousarray(a).tobytes(), name
        assert b.flags.writeable
    assert back["crops"]["again"] is back["depth"]["floats"]  # one array, stored once
    assert (tmp_path / "output.pkl").stat().st_size < sum(a.nbytes for a in arrays.values())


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
