"""Training on tiny synthetic rooms: the loss falls, a resumed run continues from its
saved step and ends exactly where the uninterrupted run does, validation runs on
held-out rooms, and the output is a loadable safetensors model with its card."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("safetensors")

from models.avggt import train as train_mod  # noqa: E402
from models.avggt.data import RoomSettings, Samples, room_samples  # noqa: E402
from models.avggt.loading import load, read_card  # noqa: E402

ROOMS = dict(pano_size=128, n_objects=4)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("avggt-data")


def _settings(out: Path, data: Path, **kw) -> train_mod.TrainSettings:
    base = train_mod.TrainSettings(
        out=out,
        data=data,
        preset="tiny",
        train_seeds=[3, 4],
        val_seeds=[7],
        generators=["oracle"],
        steps=24,
        batch=6,
        lr=3e-3,
        save_every=6,
        val_every=12,
        log_every=6,
        augment=False,
        threads=1,
        **ROOMS,
    )
    return replace(base, **kw)


def test_room_samples_are_labelled_exactly_and_cached(data_dir):
    settings = RoomSettings(side=56, **ROOMS)
    built = room_samples([3], ["oracle"], settings, data_dir, log=lambda m: None)
    assert len(built) >= 2 and built.exact.all()
    assert built.images.shape[1:] == (5, 56, 56, 3) and built.depths.shape[1:] == (5, 56, 56)
    assert np.isnan(built.depths[:, 0][~built.masks[:, 0]]).all()  # crop depth only inside the mask
    # The exact label places the oracle's asset on the ground-truth surface.
    for T, a, g in zip(built.T, built.asset_points, built.gt_points):
        placed = a @ T[:3, :3].T + T[:3, 3]
        nearest = np.sqrt(((placed[:, None] - g[None]) ** 2).sum(-1)).min(1)
        assert np.median(nearest) < 0.05
    cached = list(data_dir.glob("room-3-oracle-*.npz"))
    assert len(cached) == 1
    again = Samples.load(cached[0])
    assert np.array_equal(again.T, built.T)


def test_training_loss_falls_and_resume_continues_from_the_saved_step(tmp_path, data_dir):
    lines: list[str] = []
    part = train_mod.train(_settings(tmp_path / "a", data_dir, stop_at=12), log=lines.append)
    assert part["step"] == 12
    assert not (tmp_path / "a" / "model.safetensors").exists()
    assert torch.load(tmp_path / "a" / "state.pt", weights_only=False)["step"] == 12

    lines.clear()
    resumed = train_mod.train(_settings(tmp_path / "a", data_dir), log=lines.append)
    assert any("resuming from step 12" in line for line in lines)
    assert any("ETA" in line for line in lines)
    assert [r["step"] for r in resumed["val_curve"]] == [12, 24]
    steps = [r["step"] for r in torch.load(tmp_path / "a" / "state.pt", weights_only=False)["history"]["train"]]
    assert steps == list(range(1, 25))

    whole = train_mod.train(_settings(tmp_path / "b", data_dir), log=lambda m: None)
    a, b = load(tmp_path / "a" / "model.safetensors"), load(tmp_path / "b" / "model.safetensors")
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.allclose(va, vb, atol=1e-5), k  # the resumed run is the uninterrupted one

    losses = [r["loss"] for r in torch.load(tmp_path / "b" / "state.pt", weights_only=False)["history"]["train"]]
    assert np.mean(losses[-4:]) < 0.8 * np.mean(losses[:4])

    cfg, card = read_card(tmp_path / "b" / "model.safetensors")
    assert cfg.img_size == 56 and card["data"]["val_seeds"] == [7] and card["data"]["train_seeds"] == [3, 4]
    assert card["validation"]["step"] == 24 and "val_rot_deg_median" in card["validation"]
    assert json.loads((tmp_path / "b" / "model_card.json").read_text())["step"] == whole["step"] == 24


def test_cli_documents_gpu_fine_tuning_and_refuses_overlapping_seeds(tmp_path, data_dir, capsys):
    text = train_mod.parser().format_help()
    assert "--device" in text and "--init" in text and "--freeze" in text
    code = train_mod.main(
        [
            "--out",
            str(tmp_path / "x"),
            "--data",
            str(data_dir),
            "--preset",
            "tiny",
            "--train-seeds",
            "3",
            "--val-seeds",
            "3",
            "--generators",
            "oracle",
            "--pano-size",
            "128",
            "--objects",
            "4",
            "--threads",
            "1",
        ]
    )
    assert code == 2 and "overlap" in capsys.readouterr().err
