"""`background.layout=horizon`: HorizonNet (`models.layout`) on tiny random-initialised
models of the production class, saved in the release's checkpoint format into a
temporary models folder and loaded through the production path. With random weights the
tests check what does not depend on training: the published checkpoint's key layout,
loading and its errors, the seam handling, the frames and shapes of the output, the
registry's readiness and fetch command, and the fallback to the classical layout."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from horizon_helpers import FAR_FLOOR, constant_net, save_checkpoint, tiny_net

from models.cache import ModelCache
from models.layout import loading
from models.layout.backend import horizon_layout, predict
from models.layout.horizonnet import HorizonNet, SeamConv2d
from pipeline import registry
from pipeline.backends import HORIZONNET
from pipeline.background.robust import check_layout
from pipeline.cli import learned_summary, main
from pipeline.commands.models import model_rows
from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from pipeline.runner import Pipeline

H_CAM = 1.6


@pytest.fixture
def models_dir(tmp_path, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    return tmp_path


def _pano(seed: int = 0, height: int = 256) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, 2 * height, 3), dtype=np.uint8)


# --- the published layout ------------------------------------------------------------------

#: Entries of the release's resnet50_rnn state dict, from its model definition: ResNet-50's
#: trunk (torchvision's 320 entries less fc's weight and bias), 4 x 4 row-halving blocks of
#: a convolution (weight, bias) and a batch norm (5), the 2-layer bidirectional LSTM (4 per
#: layer and direction) and the linear layer (2).
PUBLISHED_ENTRIES = 318 + 16 * 7 + 16 + 2
#: Parameters: the trunk (torchvision's 25,557,032 for ResNet-50 less fc's 2,049,000), the
#: height compression of the stages' 256, 512, 1024 and 2048 channels, the LSTM (1024 -> 512
#: per direction) and the 1024 -> 12 linear layer: 326 MB of float32, the size of the file.
PUBLISHED_PARAMETERS = 23_508_032 + 45_450_720 + 12_599_296 + 12_300
#: Names and shapes of the release's checkpoint (convolutions the release pads across the
#: seam are wrapped, their weights at index 1).
PUBLISHED_SHAPES = {
    "feature_extractor.encoder.conv1.1.weight": (64, 3, 7, 7),
    "feature_extractor.encoder.bn1.running_var": (64,),
    "feature_extractor.encoder.layer1.0.conv1.weight": (64, 64, 1, 1),
    "feature_extractor.encoder.layer1.0.conv2.1.weight": (64, 64, 3, 3),
    "feature_extractor.encoder.layer1.0.downsample.0.weight": (256, 64, 1, 1),
    "feature_extractor.encoder.layer2.0.conv2.1.weight": (128, 128, 3, 3),
    "feature_extractor.encoder.layer3.5.bn3.num_batches_tracked": (),
    "feature_extractor.encoder.layer4.2.conv3.weight": (2048, 512, 1, 1),
    "reduce_height_module.ghc_lst.0.layer.0.layers.0.1.weight": (128, 256, 3, 3),
    "reduce_height_module.ghc_lst.0.layer.3.layers.0.1.bias": (32,),
    "reduce_height_module.ghc_lst.3.layer.0.layers.0.1.weight": (1024, 2048, 3, 3),
    "reduce_height_module.ghc_lst.3.layer.3.layers.1.running_mean": (256,),
    "bi_rnn.weight_ih_l0": (2048, 1024),
    "bi_rnn.weight_hh_l0_reverse": (2048, 512),
    "bi_rnn.weight_ih_l1": (2048, 1024),
    "bi_rnn.bias_hh_l1_reverse": (2048,),
    "linear.weight": (12, 1024),
    "linear.bias": (12,),
}


def test_the_full_size_model_has_the_published_checkpoints_layout():
    with torch.device("meta"):
        net = HorizonNet("resnet50", True)
    state = net.state_dict()
    assert len(state) == PUBLISHED_ENTRIES
    assert sum(p.numel() for p in net.parameters()) == PUBLISHED_PARAMETERS
    for name, shape in PUBLISHED_SHAPES.items():
        assert tuple(state[name].shape) == shape, name
    # The normalisation constants are not in the checkpoints.
    assert "x_mean" not in state and "x_std" not in state


def test_a_seam_convolution_wraps_the_columns():
    torch.manual_seed(0)
    conv = SeamConv2d(2, 3, 3)
    x = torch.rand(1, 2, 6, 16)
    with torch.no_grad():
        # Rolling the columns rolls the output: no seam at the image's edge.
        assert torch.allclose(conv(torch.roll(x, 5, dims=3)), torch.roll(conv(x), 5, dims=3), atol=1e-6)
        # Rows are zero-padded: rolling them does not commute.
        assert not torch.allclose(conv(torch.roll(x, 2, dims=2)), torch.roll(conv(x), 2, dims=2), atol=1e-3)


# --- loading ---------------------------------------------------------------------------------


def test_a_saved_tiny_model_loads_once_and_predicts_in_our_frame(models_dir):
    net = tiny_net()
    save_checkpoint(net, models_dir)
    loaded = loading.load()
    assert loaded is loading.load()  # cached per process
    assert not loaded.training
    assert torch.equal(loaded.linear.weight, net.linear.weight)
    c = predict(_pano(), on="cpu")
    assert c.lon.shape == c.floor_lat.shape == c.ceiling_lat.shape == c.corner.shape == (1024,)
    assert c.lon[0] == pytest.approx(-math.pi + math.pi / 1024) and c.lon[512] == pytest.approx(math.pi / 1024)
    assert (c.floor_lat < 0).all() and (c.ceiling_lat > 0).all()
    assert ((c.corner > 0) & (c.corner < 1)).all()
    assert predict(_pano(), on="cpu") is c  # the same panorama again: no second forward pass
    # The same network on the same 1024 x 512 image: predict adds only the resize and the signs.
    image = torch.from_numpy(_pano(height=512)).permute(2, 0, 1)[None].float() / 255.0
    with torch.inference_mode():
        bon, _ = net(image)
    direct = predict(_pano(height=512), on="cpu")
    assert np.allclose(direct.floor_lat, np.clip(-bon[0, 1].numpy(), -math.pi / 2, -math.pi / 512), atol=1e-5)


def test_boundaries_become_the_room_at_the_given_camera_height(models_dir):
    # Every column: floor 0.6 rad below the horizon, ceiling 0.4 rad above.
    save_checkpoint(constant_net(floor=0.6, ceiling=0.4), models_dir)
    layout = horizon_layout(_pano(), [], H_CAM)
    assert layout.source == "horizon" and layout.camera_height == H_CAM
    assert layout.ceiling_height == pytest.approx(H_CAM * (1 + math.tan(0.4) / math.tan(0.6)))
    assert check_layout(layout) is None
    # The network fixes the room's shape in units of h; the pipeline's one height scales it.
    taller = horizon_layout(_pano(), [], 2 * H_CAM)
    assert np.allclose(taller.polygon, 2 * layout.polygon) and taller.ceiling_height == 2 * layout.ceiling_height
    # Without a height, the priors with the measured ratio, and the source says so.
    assert horizon_layout(_pano(), [], None).source == "horizon+priors"


def test_a_missing_model_is_refused_before_the_run_and_named(models_dir):
    config = PipelineConfig.model_validate({"background": {"layout": "horizon"}})
    with pytest.raises(
        Pano3DError, match=r"layout=horizon needs its weights: missing .*resnet50_rnn__mp3d\.pth .*gdown --fuzzy"
    ):
        Pipeline(config).check_backends()
    ready = dict(registry.option_readiness())
    assert not ready["background.layout=horizon"].ok
    assert "background.layout=horizon" in learned_summary() and "not ready" in learned_summary()
    with pytest.raises(Pano3DError, match="no HorizonNet checkpoint .*gdown"):
        loading.load()
    # The classical layouts need no weights.
    Pipeline(PipelineConfig()).check_backends()


def test_a_present_model_is_ready_listed_and_checked_by_pano3d_models(models_dir):
    path = save_checkpoint(tiny_net(), models_dir)
    Pipeline(PipelineConfig.model_validate({"background": {"layout": "horizon"}})).check_backends()
    assert dict(registry.option_readiness())["background.layout=horizon"].ok
    (row,) = [r for r in model_rows() if r["backend"] == "classical layout=horizon"]
    assert row["ok"] and row["status"] == "loads" and row["folder"] == str(path) and row["licence"] == "MIT"
    assert row["fetch"] == (
        "mkdir -p $PANO3D_MODELS_DIR/horizonnet && gdown --fuzzy "
        f"'{HORIZONNET.source}' -O $PANO3D_MODELS_DIR/horizonnet/resnet50_rnn__mp3d.pth"
    )


def test_a_worker_warms_the_option_once_and_its_jobs_reuse_it(models_dir, monkeypatch):
    from worker.lifecycle import warm_models

    save_checkpoint(tiny_net(), models_dir)
    monkeypatch.setattr(loading, "_cache", ModelCache())  # a fresh process's cache
    loaded = warm_models(["background.layout=horizon"])
    assert loaded == {"background.layout=horizon": [str(models_dir / HORIZONNET.path)]}
    (net,) = loading._cache.values()
    assert loading.load(on="cpu") is net
    with pytest.raises(KeyError, match="layout=horizon"):
        registry.warm("background.layout=nope", "cpu")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "missing"),  # an empty file is not there (files-only readiness)
        (b"not a torch file", "does not read as a HorizonNet checkpoint"),
        ({"state_dict": {}}, "not a HorizonNet checkpoint"),
        ({"kwargs": {"backbone": "resnet50", "use_rnn": False}, "state_dict": {}}, "LSTM variant"),
        (
            {"kwargs": {"backbone": "resnet50", "use_rnn": True, "width": 8, "blocks": [1, 1, 1, 1]}},
            r"found \['kwargs'\]",
        ),
        ("truncated", "does not match the HorizonNet it describes"),
    ],
)
def test_a_corrupt_checkpoint_is_a_clear_error(models_dir, content, message):
    path = models_dir / HORIZONNET.path
    path.parent.mkdir(parents=True)
    if content == "truncated":  # the tiny model's kwargs with a weight missing
        state = tiny_net().state_dict()
        state.pop("linear.bias")
        torch.save({"kwargs": {"width": 8, "blocks": [1, 1, 1, 1], "rnn_hidden": 16}, "state_dict": state}, path)
    elif isinstance(content, bytes):
        path.write_bytes(content)
    else:
        torch.save(content, path)
    if content == b"":
        assert message in dict(registry.option_readiness())["background.layout=horizon"].reason
        return
    with pytest.raises(Pano3DError, match=message) as err:
        loading.load()
    assert str(path) in str(err.value) and "gdown" in str(err.value)
    (row,) = [r for r in model_rows() if r["backend"] == "classical layout=horizon"]
    assert not row["ok"]


# --- the pipeline: fallback and end to end -----------------------------------------------


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("horizon_scene") / "scene"
    assert main(["synth", "--seed", "11", "--size", "256", "--objects", "2", "--out", str(out)]) == 0
    return out


def _compose(scene, out, extra=()):
    args = ["compose", str(scene), "-o", str(out), "--quiet", "--set", "background.layout=horizon"]
    args += ["--set", "export.previews=false", "--set", "generate.backend=library-label", *extra]
    assert main(args) == 0
    return json.loads((out / "transforms.json").read_text())


@pytest.mark.parametrize("depth", ["auto", "floor-prior"])
def test_compose_with_horizon_runs_end_to_end_on_a_synthetic_scene(scene, tmp_path, monkeypatch, depth):
    """With the scene's depth (auto: given) the background stage asks for the layout; without
    it the floor prior does, and its layout is the one the background keeps."""
    # Every column a likely corner, the floor 8 h away and the ceiling 0.7 h above the
    # camera: the general fit makes a round room 8 h in radius that holds every object.
    floor, ceiling = math.atan(1 / 8), math.atan(0.7 / 8)
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path / "models"))
    save_checkpoint(constant_net(floor=floor, ceiling=ceiling, corner_logit=10.0), tmp_path / "models")
    extra = ["--set", "background.manhattan=false", "--set", f"depth.backend={depth}"]
    tf = _compose(scene, tmp_path / "out", [*extra, "--workdir", str(tmp_path / "work")])
    if depth == "floor-prior":
        prior = json.loads((tmp_path / "work" / "depth" / "floor_prior.json").read_text())
        assert prior["layout"].startswith("horizon")
    layout = tf["layout"]
    assert layout["source"].startswith("horizon"), tf["warnings"]
    h = layout["camera_height"]
    assert layout["ceiling_height"] == pytest.approx(1.7 * h, rel=1e-3)
    reach = np.linalg.norm(np.array(layout["polygon"]), axis=1)
    assert np.allclose(reach, 8 * h, rtol=0.02)
    assert not any("HorizonNet" in w for w in tf["warnings"])


def test_an_implausible_horizon_room_falls_back_to_the_classical_estimate(scene, tmp_path, monkeypatch):
    # A floor boundary half a degree below the horizon everywhere: walls 100 h away.
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path / "models"))
    save_checkpoint(constant_net(floor=FAR_FLOOR, ceiling=0.4), tmp_path / "models")
    tf = _compose(scene, tmp_path / "out")
    source = tf["layout"]["source"]
    assert not source.startswith("horizon")
    (warning,) = [w for w in tf["warnings"] if "HorizonNet" in w]
    assert "implausibly far" in warning and f"(layout.source {source})" in warning
