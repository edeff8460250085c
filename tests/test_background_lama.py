"""`background.inpaint=lama` on a TorchScript stand-in for Big-LaMa: a small conv net
made here with `torch.jit.script` (same call signature as `big-lama.pt`), saved where the
backend looks for it and loaded through the production path. Big-LaMa itself is not run
here; the tests check what our code adds around it: the sphere padding (seam and poles),
the shapes, the blend and the errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline import registry
from pipeline.backends import BIG_LAMA
from pipeline.background.inpaint import inpaint, sphere_pad
from pipeline.commands.models import model_rows
from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from pipeline.runner import Pipeline

H = 64


class MaskedBlur(torch.nn.Module):
    """Fills the mask with a normalised blur of the known pixels (4 passes of a 9 x 9 box,
    reach 16 pixels), zero-padded like a network's convolutions: what lies beyond the
    input's edges is only what our padding puts there."""

    def __init__(self) -> None:
        super().__init__()
        self.box = torch.nn.Conv2d(4, 4, 9, padding=4, groups=4, bias=False)
        torch.nn.init.constant_(self.box.weight, 1.0 / 81.0)

    def forward(self, image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        known = 1.0 - mask
        x = torch.cat([image * known, known], dim=1)
        for _ in range(4):
            x = self.box(x)
        fill = x[:, :3] / x[:, 3:].clamp(min=1e-6)
        return image * known + fill * mask


@pytest.fixture
def lama(tmp_path, monkeypatch):
    path = tmp_path / BIG_LAMA.path
    path.parent.mkdir(parents=True)
    torch.jit.save(torch.jit.script(MaskedBlur()), str(path))
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    return path


def test_sphere_pad_continues_across_the_seam_and_over_the_poles():
    a = np.arange(4 * 8).reshape(4, 8)
    p = sphere_pad(a, 2, 1, 3, 2)
    assert p.shape == (4 + 3, 8 + 5)
    assert np.array_equal(p[2:6, 3:11], a)
    assert np.array_equal(p[2:6, :3], a[:, -3:]) and np.array_equal(p[2:6, -2:], a[:, :2])
    # Row -1 at column u is row 0 at column u + W/2; row -2 is row 1; the south pole alike.
    assert np.array_equal(p[1, 3:11], np.roll(a[0], 4)) and np.array_equal(p[0, 3:11], np.roll(a[1], 4))
    assert np.array_equal(p[6, 3:11], np.roll(a[3], 4))


def test_lama_fill_is_continuous_across_the_seam(lama):
    rgb = np.full((H, 2 * H, 3), 128, np.uint8)
    rgb[:, -30:] = (220, 40, 40)
    rgb[:, :30] = (40, 40, 220)
    hole = np.zeros((H, 2 * H), bool)
    hole[20:44, -6:] = hole[20:44, :6] = True
    out = inpaint(rgb, hole, None, backend="lama", height=H).astype(float)
    assert out.shape == rgb.shape
    assert np.abs(out[~hole] - rgb[~hole]).max() <= 2
    # The first and last columns agree where the hole crosses the seam (red against blue
    # would be a jump of 180 in two channels), about as much as neighbouring columns do.
    seam = np.abs(out[20:44, -1] - out[20:44, 0]).max()
    inside = np.abs(np.diff(out[20:44, -6:], axis=1)).max()
    assert seam < 0.2 * 180 and seam <= 1.5 * inside, (seam, inside)


def test_lama_fills_a_pole_from_over_the_pole(lama):
    rgb = np.full((H, 2 * H, 3), 128, np.uint8)
    rgb[:10, 74:84] = (40, 230, 40)  # half a turn from the hole, across the north pole
    hole = np.zeros((H, 2 * H), bool)
    hole[:6, 10:20] = True
    out = inpaint(rgb, hole, None, backend="lama", height=H).astype(float)
    assert out[0, 12:18, 1].mean() > 128 + 25, out[0, 12:18]


def test_lama_runs_at_the_working_height_and_blends_at_full_size(lama):
    rgb = np.full((2 * H, 4 * H, 3), 90, np.uint8)
    rgb[:, ::2] = 170  # detail the working resolution cannot hold
    hole = np.zeros(rgb.shape[:2], bool)
    hole[50:70, 100:140] = True
    out = inpaint(rgb, hole, None, backend="lama", height=H)
    assert out.shape == rgb.shape and np.array_equal(out[~hole], rgb[~hole])
    assert abs(out[55:65, 110:130].astype(float).mean() - 130) < 10


def test_lama_is_listed_and_checked_by_pano3d_models(lama):
    (row,) = [r for r in model_rows() if r["backend"] == "classical inpaint=lama"]
    assert row["ok"] and row["status"] == "loads" and row["folder"] == str(lama)
    assert row["fetch"].startswith("curl -L --create-dirs -o $PANO3D_MODELS_DIR/big-lama/big-lama.pt https://")
    lama.write_bytes(b"not a TorchScript archive")
    (row,) = [r for r in model_rows() if r["backend"] == "classical inpaint=lama"]
    assert not row["ok"] and "TorchScript" in row["status"]


def test_missing_lama_fails_before_the_run_and_at_the_call(tmp_path, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    config = PipelineConfig.model_validate({"background": {"backend": "classical", "inpaint": "lama"}})
    with pytest.raises(Pano3DError, match=r"inpaint=lama needs .*big-lama\.pt.*curl"):
        Pipeline(config).check_backends()
    hole = np.zeros((H, 2 * H), bool)
    hole[10:20, 10:20] = True
    with pytest.raises(Pano3DError, match="no Big-LaMa checkpoint .*curl -L"):
        inpaint(np.zeros((H, 2 * H, 3), np.uint8), hole, None, backend="lama", height=H)
    # The default (structured) needs no weights.
    Pipeline(PipelineConfig.model_validate({"background": {"backend": "classical"}})).check_backends()
