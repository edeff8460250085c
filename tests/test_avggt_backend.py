"""`align.backend=a-vggt` in the pipeline: it places every object with the model's own
decoded prediction, keeps the upright prior, says what is missing without a
checkpoint, and its checkpoint path is a server-only setting."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from models.avggt.backend import model_for, predict, upright  # noqa: E402
from models.avggt.config import TINY  # noqa: E402
from models.avggt.inputs import object_views  # noqa: E402
from models.avggt.loading import build, save  # noqa: E402
from pipeline import registry  # noqa: E402
from pipeline.config import load_config, server_path_keys  # noqa: E402


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = build(TINY)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))  # a non-trivial prediction (not the zero-init scale of 1)
    return save(model, tmp_path_factory.mktemp("avggt") / "model.safetensors", {"note": "test"})


def _scene(tmp_path):
    from pipeline.synth.scene import generate_scene, write_scene

    return str(write_scene(generate_scene(3, n_objects=4, size=128), tmp_path / "scene"))


def _tiny_view():
    """A 64-px crop of a grey disc 2 m ahead of the camera, with its depth."""
    from pipeline.geometry.camera import PinholeCamera
    from pipeline.scene import CropView

    side = 64
    camera = PinholeCamera.look(0.0, -10.0, 40.0, side)
    yy, xx = np.mgrid[:side, :side]
    mask = (yy - side / 2) ** 2 + (xx - side / 2) ** 2 < (side / 3) ** 2
    image = np.full((side, side, 3), 255, np.uint8)
    image[mask] = 120
    depth = np.where(mask, 2.0, np.nan).astype(np.float32)
    rgba = np.concatenate([image, 255 * mask[..., None].astype(np.uint8)], axis=2)
    return CropView(0.0, -10.0, 40.0, camera, image, mask, rgba, camera, depth, 1.4)


def test_pipeline_places_every_object_with_the_models_prediction(tmp_path, checkpoint):
    from pipeline.io import load_inputs
    from pipeline.runner import Pipeline

    cfg = load_config(
        None, ["generate.backend=oracle", "align.backend=a-vggt", f"align.avggt_weights={checkpoint}", "crops.size=64"]
    )
    inputs = load_inputs(_scene(tmp_path), config=cfg.inputs)
    state, seconds = Pipeline(cfg).run_stages(inputs, tmp_path / "work", until="align")
    assert "align" in seconds
    objects = list(state.objects.values())
    assert objects and all(o.status == "placed" for o in objects)
    model = model_for(checkpoint, "cpu")
    for obj in objects:
        T = obj.T
        assert np.isfinite(T).all()
        assert np.allclose(T[:3, 2] / np.linalg.norm(T[:3, 2]), [0, 0, 1], atol=1e-9)  # upright
        expected = predict(model, [object_views(state.crops[obj.name], obj.asset.mesh, TINY.img_size)], "cpu")[0]
        assert np.allclose(T, upright(expected), atol=1e-5)
        assert np.allclose(T[:3, 3], expected[:3, 3])


def test_upright_keeps_scale_and_translation_and_takes_the_nearest_yaw():
    yaw, tilt = math.radians(30), math.radians(8)
    Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Rx @ np.diag([0.5, 2.0, 1.2])
    T[:3, 3] = [1, 2, 3]
    U = upright(T)
    assert np.allclose(np.linalg.norm(U[:3, :3], axis=0), [0.5, 2.0, 1.2])
    assert np.allclose(U[:3, 3], [1, 2, 3])
    assert math.degrees(math.atan2(U[1, 0], U[0, 0])) == pytest.approx(30.0, abs=1e-6)


def test_without_a_checkpoint_the_backend_says_what_is_missing(tmp_path):
    from pipeline.errors import Pano3DError

    with pytest.raises(Pano3DError, match="no checkpoint at"):
        model_for(tmp_path / "absent.safetensors", "cpu")


def test_render_compare_with_a_vggt_init_adds_the_prediction_at_every_yaw_to_the_grid(tmp_path, checkpoint):
    from pipeline.io import load_inputs
    from pipeline.runner import Pipeline

    def run(*overrides):
        cfg = load_config(
            None,
            ["generate.backend=oracle", f"align.avggt_weights={checkpoint}", "crops.size=64", "align.iterations=2"]
            + list(overrides),
        )
        inputs = load_inputs(_scene(tmp_path), config=cfg.inputs)
        state, _ = Pipeline(cfg).run_stages(inputs, tmp_path / "work" / "-".join(overrides), until="align")
        return state

    from pipeline.stages.align import hint_yaws

    grid, learned = run("align.init=grid"), run("align.init=a-vggt")
    for name, obj in learned.objects.items():
        assert obj.status == "placed" and np.isfinite(obj.T).all()
        seen = {s.stage: s for s in obj.history}["align"].score["hypotheses"]
        in_grid = {s.stage: s for s in grid.objects[name].history}["align"].score["hypotheses"]
        hints = len(hint_yaws(obj, learned.crops[name]))
        # The grid's hypotheses stay; the prediction joins them, with the boxes at its
        # yaw and the opposite one (measured depth: one box each) and its translation
        # and scale at the opposite yaw, the hints' and the 8 uniform ones.
        assert seen - in_grid == 1 + 2 + (1 + hints + 8), (in_grid, seen, hints)


def test_turned_keeps_a_predictions_translation_and_scale_at_each_yaw():
    from pipeline.align.hypotheses import turned
    from pipeline.geometry.transforms import affine_from_rts, decompose_affine, yaw_matrix, yaw_of

    T = affine_from_rts(yaw_matrix(0.3), np.array([1.0, -2.0, 0.5]), np.array([0.5, 2.0, 1.2]))
    yaws = [0.0, 1.0, math.pi]
    out = turned(T, yaws)
    assert len(out) == len(yaws)
    for U, y in zip(out, yaws, strict=True):
        R, t, s = decompose_affine(U)
        assert np.allclose(t, [1.0, -2.0, 0.5]) and np.allclose(s, [0.5, 2.0, 1.2])
        assert math.remainder(yaw_of(R) - y, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_the_shipped_checkpoint_is_committed_and_loads_through_the_backend():
    """A clean clone has it: the file is tracked by git (not ignored), at most 20 MB with its
    model card beside it, is what the registry declares, and the production path (the
    default `align.avggt_weights`) loads it and predicts a finite transform."""
    import json
    import shutil
    import subprocess

    from models.avggt.backend import SHIPPED_WEIGHTS, describe, weights_path

    assert weights_path(None) == SHIPPED_WEIGHTS and SHIPPED_WEIGHTS.is_file()
    assert SHIPPED_WEIGHTS.stat().st_size <= 20 * 2**20
    card = json.loads((SHIPPED_WEIGHTS.parent / "model_card.json").read_text())
    assert card["step"] == card["steps"] and card["validation"] is not None
    repo = SHIPPED_WEIGHTS.parents[3]
    if shutil.which("git") and (repo / ".git").exists():
        for f in (SHIPPED_WEIGHTS, SHIPPED_WEIGHTS.parent / "model_card.json"):
            tracked = subprocess.run(
                ["git", "-C", str(repo), "ls-files", "--error-unmatch", str(f)], capture_output=True
            )
            assert tracked.returncode == 0, f"{f} is not committed: {tracked.stderr.decode()}"
    backend = registry.get("align", "a-vggt")
    assert [str(p) for p in backend.weight_paths()] == [str(SHIPPED_WEIGHTS)]
    found = backend.available()
    assert found.ok and str(SHIPPED_WEIGHTS) in found.reason and found.reason == describe(SHIPPED_WEIGHTS)

    import trimesh

    from models.avggt.backend import predict_transform
    from pipeline.config import AlignConfig

    T = predict_transform(_tiny_view(), trimesh.creation.box((0.5, 0.4, 0.8)), AlignConfig(), "cpu")
    assert T.shape == (4, 4) and np.isfinite(T).all() and np.all(np.linalg.norm(T[:3, :3], axis=0) > 0)


def test_the_checkpoint_path_is_a_server_setting():
    assert server_path_keys({"align": {"avggt_weights": "/etc/x", "backend": "a-vggt"}}) == ["align.avggt_weights"]
