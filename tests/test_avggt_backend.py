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


def test_pipeline_places_every_object_with_the_models_prediction(tmp_path, checkpoint, monkeypatch):
    from pipeline.io import load_inputs
    from pipeline.runner import Pipeline

    # The registry checks the declared default location; the setting picks the file used.
    monkeypatch.setenv("PANO3D_MODELS_DIR", str(tmp_path / "models"))
    save(build(TINY), tmp_path / "models" / "avggt" / "model.safetensors")  # not this one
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


def test_without_a_checkpoint_the_backend_says_what_is_missing(tmp_path, monkeypatch):
    monkeypatch.setenv("PANO3D_MODELS_DIR", str(tmp_path))
    backend = registry.get("align", "a-vggt")
    assert backend.device == "any"
    av = backend.available()
    assert not av.ok and str(tmp_path / "avggt" / "model.safetensors") in av.reason
    from pipeline.errors import Pano3DError

    with pytest.raises(Pano3DError, match="no checkpoint at"):
        model_for(tmp_path / "absent.safetensors", "cpu")


def test_the_checkpoint_path_is_a_server_setting():
    assert server_path_keys({"align": {"avggt_weights": "/etc/x", "backend": "a-vggt"}}) == ["align.avggt_weights"]
