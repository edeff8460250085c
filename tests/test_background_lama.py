"""`background.inpaint=lama` on a TorchScript stand-in for Big-LaMa: a small conv net
made here with `torch.jit.script` (same call signature as `big-lama.pt`), saved where the
backend looks for it and loaded through the production path; and on a tiny
random-initialised generator of our FFC implementation saved as a Lightning-style
`models/best.ckpt`. Big-LaMa's weights are not run here; the tests check what our code
adds around it: the sphere padding (seam and poles), the pole tiles, the shapes, the
blend, the device, the checkpoint's key layout and the errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.cache import ModelCache, torch_device
from models.generation import lama as lama_module
from models.generation.lama_ffc import Inpainter, LamaConfig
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
    path = tmp_path / BIG_LAMA.path / "big-lama.pt"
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
    # The pole tile sees the patch as the small area it is (a tenth of the blur's reach
    # is green): the fill leans green, where nothing but grey is on this side of the pole.
    assert (out[0, 12:18, 1] - out[0, 12:18, 0]).mean() > 10, out[0, 12:18]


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
    assert row["ok"] and row["status"] == "loads" and row["folder"] == str(lama.parent)
    assert row["fetch"].startswith("curl -L --create-dirs -o $PANO3D_MODELS_DIR/big-lama/big-lama.pt https://")
    lama.write_bytes(b"not a TorchScript archive")
    (row,) = [r for r in model_rows() if r["backend"] == "classical inpaint=lama"]
    assert not row["ok"] and "TorchScript" in row["status"]


def test_missing_lama_fails_before_the_run_and_at_the_call(tmp_path, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    config = PipelineConfig.model_validate({"background": {"backend": "classical", "inpaint": "lama"}})
    with pytest.raises(Pano3DError, match=r"inpaint=lama needs .*big-lama .*curl .*big-lama/big-lama\.pt"):
        Pipeline(config).check_backends()
    hole = np.zeros((H, 2 * H), bool)
    hole[10:20, 10:20] = True
    with pytest.raises(Pano3DError, match="no Big-LaMa checkpoint .*big-lama.pt nor models/best.ckpt.*curl -L"):
        inpaint(np.zeros((H, 2 * H, 3), np.uint8), hole, None, backend="lama", height=H)
    # The default (structured) needs no weights.
    Pipeline(PipelineConfig.model_validate({"background": {"backend": "classical"}})).check_backends()


def test_lama_runs_on_the_device_setting_and_refuses_a_missing_gpu(lama, monkeypatch):
    monkeypatch.setattr(lama_module, "_cache", ModelCache())
    rgb = np.full((H, 2 * H, 3), 128, np.uint8)
    hole = np.zeros((H, 2 * H), bool)
    hole[20:30, 40:50] = True
    inpaint(rgb, hole, None, backend="lama", height=H, device="cpu")
    assert [key[2] for key in lama_module._cache] == ["cpu"]
    if torch.cuda.is_available():
        return  # the refusal is for machines without CUDA
    for setting in ("cuda", "cuda:1"):
        with pytest.raises(Pano3DError, match=rf"device={setting} but torch sees no CUDA device.*device=cpu"):
            inpaint(rgb, hole, None, backend="lama", height=H, device=setting)
    assert len(lama_module._cache) == 1  # nothing loaded for them


def test_a_pole_cap_is_filled_on_its_tile_and_the_seam_stays_continuous(lama):
    """A hole over the whole north cap, red below it on one half of the turn and blue on
    the other. On the equirectangular image alone the top row is the colour straight
    below each column (a red and a blue half meeting at what is one point on the
    sphere); the pole tile sees the cap as a disc and fills its centre from both sides."""
    rgb = np.zeros((H, 2 * H, 3), np.uint8)
    rgb[:, :H] = (220, 40, 40)
    rgb[:, H:] = (40, 40, 220)
    hole = np.zeros((H, 2 * H), bool)
    hole[:7, :] = True  # latitudes above 70 degrees
    module = lama_module.load(BIG_LAMA, "cpu")
    flat = lama_module.fill_equirect(module, rgb, hole)[0, :, 0] * 255
    assert np.ptp(flat) > 100, np.ptp(flat)  # the equirectangular pass splits the pole
    out = inpaint(rgb, hole, None, backend="lama", height=H).astype(float)
    assert np.ptp(out[0, :, 0]) < 40 and 90 < out[0, :, 0].mean() < 170, out[0, :, 0]
    # Pixels facing each other across the pole (half a turn apart on row 0) are neighbours.
    assert np.abs(out[0, :H] - out[0, H:]).max() < 40
    seam = np.abs(out[:7, -1] - out[:7, 0]).max()
    inside = np.abs(np.diff(out[:7, :], axis=1)).max()
    assert seam <= max(1.5 * inside, 2.0), (seam, inside)
    assert np.abs(out[~hole] - rgb[~hole]).max() <= 2


def test_pole_tiles_resample_at_the_panoramas_resolution():
    # 64 rows: 2 tan(45 deg) 64 / pi = 40.7 pixels, rounded up to 48 (a multiple of 8).
    assert lama_module.pole_tile_size(64) == 48 and lama_module.pole_tile_size(256) % 8 == 0


TINY = """generator:
  kind: ffc_resnet
  input_nc: 4
  output_nc: 3
  ngf: 4
  n_downsampling: 3
  n_blocks: 2
  add_out_act: sigmoid
  init_conv_kwargs:
    ratio_gin: 0
    ratio_gout: 0
    enable_lfu: false
  downsample_conv_kwargs:
    ratio_gin: ${generator.init_conv_kwargs.ratio_gout}
    ratio_gout: ${generator.downsample_conv_kwargs.ratio_gin}
    enable_lfu: false
  resnet_conv_kwargs:
    ratio_gin: 0.75
    ratio_gout: ${generator.resnet_conv_kwargs.ratio_gin}
    enable_lfu: false
"""


@pytest.fixture
def lama_checkpoint(tmp_path, monkeypatch):
    """A Lightning-style big-lama folder: config.yaml (Big-LaMa's generator section, narrowed
    to 4 channels and 2 blocks) and models/best.ckpt with the generator's weights under
    `generator.` among other modules' (as the training checkpoint has the discriminator's)."""
    folder = tmp_path / BIG_LAMA.path
    (folder / "models").mkdir(parents=True)
    (folder / "config.yaml").write_text(TINY)
    torch.manual_seed(0)
    model = Inpainter(LamaConfig.from_yaml(folder / "config.yaml"))
    state = dict(model.state_dict()) | {"discriminator.model0.0.weight": torch.zeros(2, 3)}
    torch.save({"epoch": 3, "global_step": 10, "state_dict": state}, folder / "models" / "best.ckpt")
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    monkeypatch.setattr(lama_module, "_cache", ModelCache())
    return folder


def test_a_lightning_checkpoint_loads_strictly_and_fills_a_panorama(lama_checkpoint):
    config = LamaConfig.from_yaml(lama_checkpoint / "config.yaml")
    assert (config.ngf, config.n_blocks, config.down_ratio_gout, config.block_ratio) == (4, 2, 0.0, 0.75)
    rgb = np.random.default_rng(0).integers(0, 255, (H, 2 * H, 3), dtype=np.uint8)
    hole = np.zeros((H, 2 * H), bool)
    hole[24:40, 50:80] = True
    out = inpaint(rgb, hole, None, backend="lama", height=H, device="cpu")
    assert out.shape == rgb.shape and np.array_equal(out[~hole], rgb[~hole])
    assert np.abs(out[hole].astype(float) - rgb[hole]).mean() > 5  # the hole holds the generator's fill
    (module,) = lama_module._cache.values()
    assert isinstance(module, Inpainter)
    (row,) = [r for r in model_rows() if r["backend"] == "classical inpaint=lama"]
    assert row["ok"] and row["status"] == "loads", row


def test_a_checkpoint_that_does_not_fit_names_the_weights(lama_checkpoint):
    path = lama_checkpoint / "models" / "best.ckpt"
    checkpoint = torch.load(path, weights_only=True)
    del checkpoint["state_dict"]["generator.model.5.conv1.ffc.convg2g.fu.conv_layer.weight"]
    torch.save(checkpoint, path)
    hole = np.zeros((H, 2 * H), bool)
    hole[10:20, 10:20] = True
    with pytest.raises(Pano3DError, match=r"do not fit .*model\.5\.conv1\.ffc\.convg2g\.fu\.conv_layer\.weight"):
        inpaint(np.zeros((H, 2 * H, 3), np.uint8), hole, None, backend="lama", height=H)
    (lama_checkpoint / "config.yaml").write_text(TINY.replace("enable_lfu: false", "enable_lfu: true", 1))
    with pytest.raises(Pano3DError, match="enable_lfu=True, which is not built here"):
        inpaint(np.zeros((H, 2 * H, 3), np.uint8), hole, None, backend="lama", height=H)
    (lama_checkpoint / "config.yaml").write_text(TINY.replace("init_conv_kwargs.ratio_gout", "init_conv_kwargs.nope"))
    with pytest.raises(Pano3DError, match="not a LaMa config with a readable generator section.*nope"):
        inpaint(np.zeros((H, 2 * H, 3), np.uint8), hole, None, backend="lama", height=H)
    (lama_checkpoint / "config.yaml").write_text(TINY.replace("ffc_resnet", "pix2pixhd_global"))
    with pytest.raises(Pano3DError, match="kind 'pix2pixhd_global'; only LaMa's ffc_resnet"):
        inpaint(np.zeros((H, 2 * H, 3), np.uint8), hole, None, backend="lama", height=H)


#: Big-LaMa's generator as we derived it from advimman/lama (saicinpainting/training/
#: modules/ffc.py, FFCResNetGenerator; configs/training/big-lama.yaml: ngf 64, 3
#: downsamplings, 18 blocks, global ratio 0.75 from the last downsampling on, no LFU).
#: Shapes are (out, in, kh, kw) for convolutions, (in, out, kh, kw) for the transposed ones.
BIG_LAMA_KEYS = {
    "generator.model.1.ffc.convl2l.weight": (64, 4, 7, 7),
    "generator.model.1.bn_l.running_var": (64,),
    "generator.model.2.ffc.convl2l.weight": (128, 64, 3, 3),
    "generator.model.3.ffc.convl2l.weight": (256, 128, 3, 3),
    "generator.model.4.ffc.convl2l.weight": (128, 256, 3, 3),
    "generator.model.4.ffc.convl2g.weight": (384, 256, 3, 3),
    "generator.model.4.bn_g.weight": (384,),
    "generator.model.5.conv1.ffc.convl2l.weight": (128, 128, 3, 3),
    "generator.model.5.conv1.ffc.convl2g.weight": (384, 128, 3, 3),
    "generator.model.5.conv1.ffc.convg2l.weight": (128, 384, 3, 3),
    "generator.model.5.conv1.ffc.convg2g.conv1.0.weight": (192, 384, 1, 1),
    "generator.model.5.conv1.ffc.convg2g.conv1.1.running_mean": (192,),
    "generator.model.5.conv1.ffc.convg2g.fu.conv_layer.weight": (384, 384, 1, 1),
    "generator.model.5.conv1.ffc.convg2g.fu.bn.weight": (384,),
    "generator.model.5.conv1.ffc.convg2g.conv2.weight": (384, 192, 1, 1),
    "generator.model.22.conv2.bn_g.num_batches_tracked": (),
    "generator.model.24.weight": (512, 256, 3, 3),
    "generator.model.24.bias": (256,),
    "generator.model.25.weight": (256,),
    "generator.model.27.weight": (256, 128, 3, 3),
    "generator.model.30.weight": (128, 64, 3, 3),
    "generator.model.31.running_mean": (64,),
    "generator.model.34.weight": (3, 64, 7, 7),
    "generator.model.34.bias": (3,),
}


def test_the_big_lama_config_has_the_checkpoints_key_names_and_shapes():
    with torch.device("meta"):
        model = Inpainter(LamaConfig())
    state = model.state_dict()
    for key, shape in BIG_LAMA_KEYS.items():
        assert tuple(state[key].shape) == shape, key
    indices = {int(k.split(".")[2]) for k in state}
    # 0 and 33 are reflection pads, 23 the concatenation, 26/29/32 ReLUs, 35 the sigmoid.
    assert indices == set(range(1, 23)) | {24, 25, 27, 28, 30, 31, 34}
    assert not any("convg2l" in k for k in state if k.startswith(("generator.model.1.", "generator.model.4.")))
    params = sum(p.numel() for p in model.parameters())
    assert 50e6 < params < 52e6, params  # "Big LaMa ... 51M parameters" (LaMa paper, table 1)


def test_the_background_stage_passes_the_job_device_to_lama(lama, monkeypatch):
    from pathlib import Path

    from pipeline.scene import Instance, Panorama, SceneInputs
    from pipeline.stages.background import classical
    from pipeline.stages.base import PipelineState, StageContext

    monkeypatch.setattr(lama_module, "_cache", ModelCache())
    rgb = np.full((H, 2 * H, 3), 128, np.uint8)
    mask = np.zeros((H, 2 * H), bool)
    mask[30:40, 60:70] = True
    rgb[mask] = 250
    state = PipelineState(inputs=SceneInputs(Panorama(rgb), [Instance("chair_0", "chair", mask=mask)]))
    for device in ("cpu", "cuda"):
        config = PipelineConfig.model_validate(
            {"device": device, "background": {"backend": "classical", "inpaint": "lama", "layout": "box"}}
        )
        ctx = StageContext("background", config, Path("."), None, lambda *a: None, lambda: None)
        if device == "cuda" and not torch.cuda.is_available():
            with pytest.raises(Pano3DError, match="device=cuda but torch sees no CUDA device"):
                classical(state, ctx)
            continue
        inpainted = classical(state, ctx)["background"].inpainted
        assert inpainted[35, 65].max() < 200  # the object is gone
        assert str(torch_device(device)) in [key[2] for key in lama_module._cache]
