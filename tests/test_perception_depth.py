"""`depth.backend=depth-anything` (models/perception/depth.py): z-depth tiles to ray
length, per-tile scales fitted on the overlaps, one seamless panorama; the production
loading and inference on a tiny random-initialised `DepthAnythingForDepthEstimation`
saved in a temporary $PANO3D_MODELS_DIR (nothing downloaded)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("transformers", reason="the learned backends need the `models` extra (transformers)")

from perception_helpers import save_depth_anything

from models.perception import depth, tiles
from pipeline import registry
from pipeline.backends import DEPTH_ANYTHING
from pipeline.config import DepthConfig
from pipeline.errors import Pano3DError
from pipeline.geometry import PinholeCamera
from pipeline.geometry.equirect import pixel_grid_directions

H = 64


def _room_ray_length(height: int) -> np.ndarray:
    """(H, 2H) ray length from a camera 1.5 m above the floor of a 5 x 4 x 2.7 m box room."""
    d = pixel_grid_directions(height)
    lo, hi = np.array([-2.0, -1.5, -1.5]), np.array([3.0, 2.5, 1.2])
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, hi / d, np.where(d < 0, lo / d, np.inf))
    return t.min(axis=-1)


def _tiles(fov=90.0, overlap=0.25, side=56) -> list[PinholeCamera]:
    return [PinholeCamera.look(lon, lat, fov, side) for lon, lat in tiles.tile_directions(fov, overlap)]


def _true_zdepth(camera: PinholeCamera, ray: np.ndarray) -> np.ndarray:
    """The tile's z-depth of a panorama ray length (nearest sample of each pixel's ray)."""
    _, dirs = camera.world_rays()
    u = ((np.arctan2(dirs[..., 0], dirs[..., 1]) / (2 * np.pi) + 0.5) * 2 * ray.shape[0]).astype(int) % (
        2 * ray.shape[0]
    )
    v = np.clip(
        ((0.5 - np.arcsin(np.clip(dirs[..., 2], -1, 1)) / np.pi) * ray.shape[0]).astype(int), 0, ray.shape[0] - 1
    )
    axis = camera.c2w[:3, 2]
    return ray[v, u] * (dirs @ axis)


def test_a_constant_z_tile_becomes_the_ray_length_pattern():
    camera = PinholeCamera.look(30.0, -20.0, 90.0, 56)
    log, weight = depth.pasted_tile(camera, np.full((56, 56), 2.0, np.float32), H)
    inside = weight > 0
    assert inside.sum() > 100 and np.isfinite(log[inside]).all()
    cosine = pixel_grid_directions(H) @ camera.c2w[:3, 2]
    # ray = z / cos(angle to the optical axis): 2 m on the axis, longer towards the corners
    np.testing.assert_allclose(np.exp(log[inside]), 2.0 / cosine[inside], rtol=0.02)
    assert np.exp(log[inside]).max() > 2.0 * 1.5


def test_tiles_with_known_scale_errors_are_aligned_into_one_seamless_panorama():
    truth = _room_ray_length(256)
    cameras = _tiles()
    rng = np.random.default_rng(0)
    errors = np.exp(rng.uniform(np.log(0.7), np.log(1.4), len(cameras)))
    zdepths = [(_true_zdepth(c, truth) * e).astype(np.float32) for c, e in zip(cameras, errors)]
    logs = np.stack([depth.pasted_tile(c, z, H)[0] for c, z in zip(cameras, zdepths)])
    scales = depth.fit_log_scales(logs)
    assert abs(scales.mean()) < 1e-9
    # each tile's error undone, up to their common (geometric-mean) factor
    np.testing.assert_allclose(np.log(errors) + scales, np.log(errors).mean(), atol=0.02)
    out = depth.blend(cameras, zdepths, scales, H)
    assert out.shape == (H, 2 * H) and out.dtype == np.float32 and np.isfinite(out).all()
    ratio = out / _room_ray_length(H) / np.exp(np.log(errors).mean())
    # no seam: the same factor everywhere (nearest sampling of the truth costs a few %)
    assert np.median(np.abs(ratio - 1)) < 0.02 and np.percentile(np.abs(ratio - 1), 99) < 0.1
    # unaligned, the tiles disagree by their errors
    unaligned = depth.blend(cameras, zdepths, np.zeros(len(cameras)), H) / _room_ray_length(H)
    assert np.percentile(np.abs(unaligned / np.median(unaligned) - 1), 99) > 0.1


def test_the_tiny_model_gives_a_metric_panorama_through_the_production_path(tmp_path, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    assert not registry.get("depth", "depth-anything").available().ok
    with pytest.raises(Pano3DError, match="hf download depth-anything/Depth-Anything-V2-Metric-Indoor-Small-hf"):
        depth.estimate(np.zeros((H, 2 * H, 3), np.uint8), DepthConfig(tile_size=56))
    save_depth_anything(tmp_path / DEPTH_ANYTHING.path)
    assert registry.get("depth", "depth-anything").available().ok
    rgb = np.random.default_rng(0).integers(0, 255, (H, 2 * H, 3), dtype=np.uint8)
    out = depth.estimate(rgb, DepthConfig(backend="depth-anything", tile_size=56))
    assert out.shape == (H, 2 * H) and out.dtype == np.float32
    assert np.isfinite(out).all() and (out > 0).all()


def test_the_tile_size_must_be_whole_patches():
    with pytest.raises(ValueError, match="multiple of 14"):
        DepthConfig(tile_size=100)


def test_the_depth_stage_gives_the_pipeline_a_depth_and_a_camera_height(tmp_path, monkeypatch):
    from pathlib import Path

    from pipeline.config import config_from_dict
    from pipeline.io import load_inputs
    from pipeline.runner import Pipeline

    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path / "models"))
    save_depth_anything(tmp_path / "models" / DEPTH_ANYTHING.path)
    example = Path(__file__).resolve().parents[1] / "examples" / "bedroom"
    inputs = load_inputs(str(example / "panoramas" / "pano.png"), masks=str(example / "masks" / "pano"))
    config = config_from_dict({"depth": {"backend": "depth-anything", "tile_size": 56}})
    state, _ = Pipeline(config).run_stages(inputs, tmp_path / "work", until="depth")
    H = inputs.panorama.height
    assert state.depth_source == "depth-anything" and state.depth.shape == (H, 2 * H)
    assert np.isfinite(state.depth).all() and (state.depth > 0).all()
    assert state.camera_height > 0
