"""Checkpoints: a safetensors round trip with config and model card, strict key checks
with errors that name the keys, and starting an A-VGGT from a VGGT-style checkpoint."""

from __future__ import annotations

from dataclasses import replace

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from models.avggt.config import TINY  # noqa: E402
from models.avggt.loading import CheckpointError, build, init_from_vggt, load, read_card, save  # noqa: E402


def _model(cfg=TINY, seed=0):
    torch.manual_seed(seed)
    model = build(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return model.eval()


def test_safetensors_round_trip_gives_the_same_outputs(tmp_path):
    model = _model()
    path = save(model, tmp_path / "m.safetensors", card={"step": 7, "data_seeds": [1, 2]})
    loaded = load(path)
    assert loaded.cfg == TINY
    images = torch.rand(1, 3, 3, 56, 56)
    with torch.no_grad():
        assert torch.equal(model(images).poses, loaded(images).poses)
    cfg, card = read_card(path)
    assert cfg == TINY and card == {"step": 7, "data_seeds": [1, 2]}
    assert not (tmp_path / "m.safetensors.tmp").exists()


def test_loading_names_missing_unexpected_and_misshaped_keys(tmp_path):
    from safetensors.torch import load_file, save_file

    path = save(_model(), tmp_path / "m.safetensors")
    state = load_file(str(path))
    meta = {"config": __import__("json").dumps(TINY.to_dict())}

    broken = dict(state)
    del broken["camera_head.embed_pose.weight"]
    broken["camera_head.extra.weight"] = torch.zeros(2)
    broken["aggregator.camera_token"] = torch.zeros(1, 2, 1, 8)
    save_file(broken, str(tmp_path / "bad.safetensors"), metadata=meta)
    with pytest.raises(CheckpointError) as err:
        load(tmp_path / "bad.safetensors")
    text = str(err.value)
    assert "1 missing key(s): camera_head.embed_pose.weight" in text
    assert "1 unexpected key(s): camera_head.extra.weight" in text
    assert "aggregator.camera_token (1, 2, 1, 8)" in text

    with pytest.raises(CheckpointError, match="does not fit"):
        load(path, replace(TINY, depth=3))  # the file and the configuration disagree
    save_file(state, str(tmp_path / "nometa.safetensors"))
    with pytest.raises(CheckpointError, match="carries no A-VGGT configuration"):
        load(tmp_path / "nometa.safetensors")
    assert load(tmp_path / "nometa.safetensors", TINY).cfg == TINY
    with pytest.raises(CheckpointError, match="no weights file"):
        load(tmp_path / "absent.safetensors")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read"):
        load(tmp_path / "junk.pt", TINY)


def test_start_from_a_vggt_checkpoint_keeps_the_new_parts_initialised(tmp_path):
    vggt = _model(replace(TINY, conditioning=False, scale_head=False), seed=3)
    state = vggt.state_dict() | {"depth_head.x": torch.zeros(3), "track_head.y": torch.zeros(2)}
    torch.save(state, tmp_path / "model.pt")  # VGGT's release format: a plain state dict
    avggt = build(TINY)
    new = init_from_vggt(avggt, tmp_path / "model.pt")
    assert new and all(
        k.startswith(
            (
                "aggregator.pose_embeddings",
                "aggregator.camera_adapters",
                "aggregator.depth_",
                "camera_head.empty_scale",
                "camera_head.embed_scale",
                "camera_head.scale_branch",
            )
        )
        for k in new
    )
    loaded = avggt.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in vggt.state_dict().items())
    assert torch.count_nonzero(loaded["aggregator.camera_adapters.0.weight"]) == 0  # still zero: VGGT behaviour
    images = torch.rand(1, 3, 3, 56, 56)
    with torch.no_grad():
        assert torch.allclose(avggt.eval()(images).poses, vggt(images).poses, atol=1e-6)

    torch.save({k: v for k, v in state.items() if not k.startswith("camera_head.trunk")}, tmp_path / "cut.pt")
    with pytest.raises(CheckpointError, match="missing key"):
        init_from_vggt(build(TINY), tmp_path / "cut.pt")
