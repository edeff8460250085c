"""Learned perception (`segment.backend=grounded-sam`, models/perception): tiles that
cover the sphere, boxes taken to the sphere and merged across tiles and the seam, and
the production loading and inference code on tiny random-initialised models of the
published classes saved in a temporary $PANO3D_MODELS_DIR (nothing downloaded)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("transformers", reason="the learned backends need the `models` extra (transformers)")

from perception_helpers import save_grounding_dino, save_perception_models, save_sam

from models.perception import backend, tiles
from pipeline import registry
from pipeline.backends import GROUNDING_DINO, SAM
from pipeline.config import SegmentConfig
from pipeline.errors import Pano3DError
from pipeline.geometry import PinholeCamera, lonlat_to_direction
from pipeline.io.boxes import box_region
from pipeline.scene import Instance, Panorama

SIDE = 128
EXAMPLE_PANO = Path(__file__).resolve().parents[1] / "examples" / "bedroom" / "panoramas" / "pano.png"


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory):
    return save_perception_models(tmp_path_factory.mktemp("models"))


@pytest.fixture
def with_models(models_dir, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(models_dir))
    return models_dir


def _patch_box(camera: PinholeCamera, lon_deg: float, lat_deg: float, half_deg: float) -> np.ndarray:
    """The tile box (x0, y0, x1, y1) of a lon/lat square of half side `half_deg` around (lon, lat)."""
    lon, lat = np.meshgrid(
        np.radians(np.linspace(lon_deg - half_deg, lon_deg + half_deg, 21)),
        np.radians(np.linspace(lat_deg - half_deg, lat_deg + half_deg, 21)),
    )
    uv, z = camera.project(lonlat_to_direction(lon, lat).reshape(-1, 3))
    assert (z > 0).all()
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


def _detection(lon_tile: float, lat_tile: float, lon: float, lat: float, score: float, label="chair"):
    camera = PinholeCamera.look(lon_tile, lat_tile, 90.0, SIDE)
    box = _patch_box(camera, lon, lat, 8.0)
    return backend.Detection(box, score, label, 0, tiles.footprint(box, camera)), camera


@pytest.mark.parametrize("fov, overlap", [(90.0, 0.25), (60.0, 0.3), (120.0, 0.1)])
def test_tiles_cover_the_whole_sphere(fov, overlap):
    covered = np.zeros(tiles.GRID_HEIGHT * 2 * tiles.GRID_HEIGHT, bool)
    for lon, lat in tiles.tile_directions(fov, overlap):
        camera = PinholeCamera.look(lon, lat, fov, SIDE)
        # Each cell must be well inside some tile (a 5 % margin), not on its very border.
        covered |= tiles.footprint(np.array([0.05, 0.05, 0.95, 0.95]) * SIDE, camera)
    assert covered.all()


def test_a_box_on_one_tile_lands_at_its_longitude_and_latitude():
    for lon_tile, lat_tile, lon, lat in [(100.0, -20.0, 120.0, -35.0), (-170.0, 0.0, 175.0, 10.0)]:
        det, camera = _detection(lon_tile, lat_tile, lon, lat, 0.9)
        got_lon, got_lat = tiles.box_centre_lonlat(det.box, camera)
        assert abs((got_lon - lon + 180) % 360 - 180) < 1.0 and abs(got_lat - lat) < 1.0
        # its footprint on the sphere holds the patch's centre cell
        u = int((math.radians(lon) / (2 * math.pi) + 0.5) * 2 * tiles.GRID_HEIGHT)
        v = int((0.5 - math.radians(lat) / math.pi) * tiles.GRID_HEIGHT)
        assert det.footprint.reshape(tiles.GRID_HEIGHT, -1)[v, u]


def test_one_object_seen_by_two_tiles_across_the_seam_is_merged_into_one():
    # A chair at lon 179 seen by a tile at lon 150 and by one at lon -150 (across the seam),
    # the second cut by its border; another chair far away stays separate.
    a, _ = _detection(150.0, 0.0, 179.0, -10.0, 0.8)
    b, _ = _detection(-150.0, 0.0, 179.0, -10.0, 0.9)
    b.tile = 1
    far, _ = _detection(0.0, 0.0, 10.0, -10.0, 0.7)
    far.tile = 2
    assert tiles.spherical_iou(a.footprint, b.footprint) > 0.8
    merged = backend.merge([a, b, far], SegmentConfig(tile_size=SIDE), SIDE)
    assert len(merged) == 2
    best = merged[0]
    assert best.score == 0.9  # the group keeps its best score ...
    margin = {d.tile: tiles.edge_margin(d.box, SIDE) for d in (a, b)}
    assert best.tile == max(margin, key=margin.get)  # ... and the tile that holds the box best
    assert merged[1].tile == 2


def test_spherical_nms_keeps_the_best_of_overlapping_boxes_only():
    a, _ = _detection(0.0, 0.0, 0.0, 0.0, 0.5)
    shifted, _ = _detection(0.0, 0.0, 8.0, 0.0, 0.9)  # 8 of 16 deg shared in longitude: IoU 8 / 24
    same, _ = _detection(30.0, 0.0, 0.0, 0.0, 0.7)  # the same patch seen from another tile
    fps = [a.footprint, shifted.footprint, same.footprint]
    assert 0.25 < tiles.spherical_iou(a.footprint, shifted.footprint) < 0.45
    assert tiles.spherical_nms(fps, np.array([0.5, 0.9, 0.7]), 0.5) == [[1], [2, 0]]
    assert tiles.spherical_nms(fps, np.array([0.5, 0.9, 0.7]), 0.2) == [[1, 2, 0]]
    assert tiles.spherical_iou(np.zeros_like(a.footprint), np.zeros_like(a.footprint)) == 0.0


def test_the_backend_is_declared_and_available_only_with_its_weights(tmp_path, monkeypatch, models_dir):
    b = registry.get("segment", "grounded-sam")
    assert b.device == "any" and {w.path for w in b.weights} == {GROUNDING_DINO.path, SAM.path}
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    found = b.available()
    assert not found.ok and "grounding-dino-tiny" in found.reason and registry.MODELS_DIR_ENV in found.reason
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(models_dir))
    assert b.available().ok


def test_detection_on_the_tiny_models_gives_named_panorama_masks(with_models):
    rgb = np.random.default_rng(0).integers(0, 255, (128, 256, 3), dtype=np.uint8)
    config = SegmentConfig(backend="grounded-sam", tile_size=SIDE, labels=["piano"])
    assert backend.detection_labels(config)[-1] == "piano"
    found, warnings = backend.detect_instances(rgb, config, min_pixels=4, max_instances=5)
    assert 0 < len(found) <= 5 and any("kept the 5 best" in w for w in warnings)
    labels = set(backend.detection_labels(config))
    for inst in found:
        assert inst.mask.shape == (128, 256) and inst.mask.dtype == bool and inst.mask.sum() >= 4
        assert inst.label in labels
        stem, _, k = inst.name.rpartition("_")
        assert stem == inst.label.replace(" ", "_") and k.isdigit()
    # names count per label from 0
    by_label: dict[str, list[int]] = {}
    for inst in found:
        by_label.setdefault(inst.label, []).append(int(inst.name.rpartition("_")[2]))
    assert all(sorted(v) == list(range(len(v))) for v in by_label.values())


def test_a_box_prompt_across_the_seam_goes_to_sam_and_stays_inside_its_box(with_models):
    rgb = np.random.default_rng(1).integers(0, 255, (128, 256, 3), dtype=np.uint8)
    box = (240.0, 60.0, 20.0, 100.0)  # wraps: x >= 240 or x <= 20
    inst = Instance("chair_0", "chair", None, box)
    given = Instance("table_0", "table", np.zeros((128, 256), bool))
    out = backend.sam_boxes(Panorama(rgb), [inst, given], SegmentConfig(tile_size=SIDE))
    assert out[1] is given
    mask = out[0].mask
    assert mask.shape == (128, 256) and mask.dtype == bool
    assert not (mask & ~box_region(box, 128)).any()


def test_a_missing_folder_says_where_and_how_to_fetch_it(tmp_path, monkeypatch):
    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    with pytest.raises(Pano3DError) as err:
        backend.check_detector(tmp_path / GROUNDING_DINO.path)
    assert str(tmp_path / "grounding-dino-tiny") in str(err.value)
    assert "hf download IDEA-Research/grounding-dino-tiny --local-dir" in str(err.value)


def test_a_corrupt_or_wrong_folder_is_a_clear_error(tmp_path):
    sam = save_sam(tmp_path / "sam")
    weights = sam / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])  # a download cut short
    with pytest.raises(Pano3DError, match="does not load as SamModel"):
        backend.check_sam(sam)
    no_config = save_sam(tmp_path / "sam2")
    (no_config / "config.json").unlink()
    with pytest.raises(Pano3DError, match="no config.json"):
        backend.check_sam(no_config)
    # a SAM where Grounding DINO belongs
    wrong = save_sam(tmp_path / "wrong")
    with pytest.raises(Pano3DError, match="holds a .sam. model, not the .grounding-dino. model"):
        backend.check_detector(wrong)


def test_pano3d_models_lists_every_weighted_backend(tmp_path, monkeypatch, capsys):
    from pipeline.cli import main

    monkeypatch.setenv(registry.MODELS_DIR_ENV, str(tmp_path))
    save_grounding_dino(tmp_path / GROUNDING_DINO.path)
    (tmp_path / SAM.path).mkdir()  # there, but empty: does not load
    assert main(["models", "--json"]) == 0
    rows = {(r["backend"], r["folder"]): r for r in json.loads(capsys.readouterr().out)["models"]}
    dino = rows[("grounded-sam", str(tmp_path / "grounding-dino-tiny"))]
    assert dino["ok"] and dino["status"] == "loads" and dino["licence"] == "Apache-2.0" and dino["device"] == "any"
    sam = rows[("grounded-sam", str(tmp_path / "sam-vit-base"))]
    assert not sam["ok"] and "config.json" in sam["status"]
    assert sam["fetch"] == "hf download facebook/sam-vit-base --local-dir $PANO3D_MODELS_DIR/sam-vit-base"
    from models.avggt.backend import SHIPPED_WEIGHTS

    assert rows[("a-vggt", str(SHIPPED_WEIGHTS))]["source"] is None  # shipped, trained here: nothing to fetch
    assert main(["models"]) == 0
    text = capsys.readouterr().out
    assert "[x] segment.backend=grounded-sam" in text and "[ ] segment.backend=grounded-sam" in text


def test_a_panorama_alone_loads_with_no_instance_only_for_a_detecting_segmenter():
    from pipeline.io import load_inputs

    with pytest.raises(Pano3DError, match="segment.backend=grounded-sam"):
        load_inputs(str(EXAMPLE_PANO))
    assert SegmentConfig(backend="grounded-sam").detects and not SegmentConfig().detects
    inputs = load_inputs(str(EXAMPLE_PANO), detect=True)
    assert inputs.instances == [] and inputs.panorama.rgb.ndim == 3


def test_the_segment_stage_sends_box_prompts_to_sam_and_detects_without_instances(with_models, tmp_path):
    from pipeline.config import config_from_dict
    from pipeline.io import load_inputs
    from pipeline.runner import Pipeline

    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({"bed_0": [50, 150, 200, 225], "lamp_0": [490, 120, 20, 165]}))  # lamp wraps
    config = config_from_dict(
        {"segment": {"backend": "grounded-sam", "tile_size": SIDE}, "inputs": {"min_mask_pixels": 1}}
    )
    inputs = load_inputs(str(EXAMPLE_PANO), boxes=str(boxes), config=config.inputs)
    state, _ = Pipeline(config).run_stages(inputs, tmp_path / "boxes", until="segment")
    H = inputs.panorama.height
    for inst in state.inputs.instances:
        assert inst.mask.shape == (H, 2 * H)
        assert not (inst.mask & ~box_region(inst.box, H)).any()
        assert state.objects[inst.name].status == "failed" or inst.mask.sum() >= 1
    config = config_from_dict(
        {
            "segment": {"backend": "grounded-sam", "tile_size": SIDE, "box_threshold": 0.05},
            "inputs": {"max_instances": 3, "min_mask_pixels": 1},
        }
    )
    alone = load_inputs(str(EXAMPLE_PANO), config=config.inputs, detect=True)
    state, _ = Pipeline(config).run_stages(alone, tmp_path / "alone", until="segment")
    names = [i.name for i in state.inputs.instances]
    assert 1 <= len(names) <= 3 and set(state.objects) == set(names)
