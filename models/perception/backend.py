"""Segment backend `grounded-sam`: objects found and masked by learned models.

- No instance given: Grounding DINO runs on perspective tiles that cover the sphere
  (`tiles.make_tiles`, `segment.tile_fov` / `tile_overlap` / `tile_size`), prompted by
  the size priors' labels (`pipeline.priors.sizes.TABLE`) plus `segment.labels`. Its
  boxes go to the sphere (footprints) and are merged across tiles and across the seam
  by spherical NMS (`segment.nms_iou`); each merged object is masked by SAM on the tile
  that holds its box furthest from the border, the mask pasted back into the
  equirectangular frame and clipped to the box's footprint. Instances are named from
  their labels, best score first: `chair_0`, `chair_1`, `coffee_table_0`.
- Box prompts: each goes straight to SAM on a perspective crop around it (the crop
  `grabcut` uses), pasted back and clipped to the box; one that fails fails alone.
- Masks given as input pass through.

The models come from `$PANO3D_MODELS_DIR` (`pipeline.backends.GROUNDING_DINO`, `SAM`),
loaded once per process and device (`loading`), on the run's device (`ctx.device`).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import cv2
import numpy as np
import torch

from models.perception import grounding, loading, sam, tiles
from pipeline.backends import GROUNDING_DINO, SAM
from pipeline.config import SegmentConfig
from pipeline.errors import Pano3DError
from pipeline.geometry import PinholeCamera, crop_for_mask, paste_to_equirect, perspective_crop
from pipeline.io.boxes import box_region
from pipeline.scene import Instance, ObjectResult, Panorama
from pipeline.segment.grabcut import CONTEXT_MARGIN
from pipeline.stages import segment as segment_stage

DETECTOR_CLASS, SAM_CLASS = "GroundingDinoForObjectDetection", "SamModel"


def detection_labels(config: SegmentConfig) -> list[str]:
    """The prompt's labels: the size priors' labels, then the user's (duplicates dropped)."""
    from pipeline.priors.sizes import TABLE, key

    out: list[str] = []
    for label in [*TABLE, *config.labels]:
        if key(label) not in out:
            out.append(key(label))
    return out


def _paste(mask: np.ndarray, camera: PinholeCamera, box: np.ndarray, height: int) -> np.ndarray:
    """(H, 2H) bool: a tile mask pasted into the panorama and clipped to the box's footprint."""
    inside = np.zeros_like(mask)
    x0, y0, x1, y1 = box
    jj, ii = np.mgrid[: mask.shape[0], : mask.shape[1]] + 0.5
    inside[(ii >= x0) & (ii <= x1) & (jj >= y0) & (jj <= y1)] = True
    pasted, _ = paste_to_equirect(mask & inside, camera, pano_height=height, interp="nearest")
    return pasted


@dataclasses.dataclass
class Detection:
    """One detection on one tile: its box (tile pixels), score, label, tile index and footprint."""

    box: np.ndarray
    score: float
    label: str
    tile: int
    footprint: np.ndarray


def detect_all(
    rgb: np.ndarray, config: SegmentConfig, check_cancel=lambda: None, *, on: torch.device | str = "cpu"
) -> tuple[list[tuple[tiles.Tile, np.ndarray]], list[Detection]]:
    """The tiles of an (H, 2H, 3) uint8 panorama and every detection on them (the
    detector on device `on`)."""
    model = loading.load_model(GROUNDING_DINO, DETECTOR_CLASS, on)
    tokenizer = loading.load_tokenizer(GROUNDING_DINO)
    chunks = grounding.prompts(tokenizer, detection_labels(config), int(model.config.max_text_len))
    covering = tiles.make_tiles(rgb, config.tile_fov, config.tile_overlap, config.tile_size)
    found = []
    for k, (tile, image) in enumerate(covering):
        check_cancel()
        for prompt in chunks:
            for box, score, label in grounding.detect(model, image, prompt, config.box_threshold):
                found.append(Detection(box, score, label, k, tiles.footprint(box, tile.camera)))
    return covering, found


def merge(found: list[Detection], config: SegmentConfig, side: int) -> list[Detection]:
    """One detection per object, best score first: spherical NMS over every tile, each
    group represented by its member furthest from its tile's border (the group's best score kept)."""
    groups = tiles.spherical_nms([d.footprint for d in found], np.array([d.score for d in found]), config.nms_iou)
    out = []
    for group in groups:
        best = max(group, key=lambda i: (tiles.edge_margin(found[i].box, side), found[i].score))
        out.append(dataclasses.replace(found[best], score=found[group[0]].score, label=found[group[0]].label))
    return out


def detect_instances(
    rgb: np.ndarray,
    config: SegmentConfig,
    min_pixels: int,
    max_instances: int,
    check_cancel=lambda: None,
    *,
    on: torch.device | str = "cpu",
) -> tuple[list[Instance], list[str]]:
    """Instances found in an (H, 2H, 3) uint8 panorama, with (H, 2H) bool masks, and
    warnings for the user (what was dropped and why); the models run on device `on`."""
    H = rgb.shape[0]
    covering, found = detect_all(rgb, config, check_cancel, on=on)
    merged = merge(found, config, config.tile_size)
    warnings = []
    if len(merged) > max_instances:
        warnings.append(
            f"grounded-sam found {len(merged)} objects; kept the {max_instances} best (inputs.max_instances)"
        )
        merged = merged[:max_instances]
    sam_model = loading.load_model(SAM, SAM_CLASS, on)
    masks: dict[int, np.ndarray] = {}
    for k in sorted({d.tile for d in merged}):
        check_cancel()
        mine = [i for i, d in enumerate(merged) if d.tile == k]
        tile, image = covering[k]
        for i, m in zip(mine, sam.masks_for_boxes(sam_model, image, np.stack([merged[i].box for i in mine]))):
            masks[i] = _paste(m, tile.camera, merged[i].box, H)
    counts: dict[str, int] = {}
    out = []
    for i, d in enumerate(merged):
        name = d.label.replace(" ", "_")
        n = int(masks[i].sum())
        if n < min_pixels:
            warnings.append(f"dropped a {d.label} (score {d.score:.2f}): its mask has {n} pixel(s)")
            continue
        out.append(Instance(f"{name}_{counts.get(name, 0)}", d.label, masks[i]))
        counts[name] = counts.get(name, 0) + 1
    return out, warnings


def sam_boxes(
    panorama: Panorama, instances: list[Instance], config: SegmentConfig, *, on: torch.device | str = "cpu"
) -> list[Instance]:
    """A SAM mask for every box-prompt instance (mask None), the others as they are
    (the signature of `pipeline.stages.segment.segment`, plus SAM's device `on`)."""
    model = loading.load_model(SAM, SAM_CLASS, on)
    H = panorama.height
    out = []
    for inst in instances:
        if inst.mask is not None or inst.box is None:
            out.append(inst)
            continue
        region = box_region(inst.box, H)
        lon, lat, fov = crop_for_mask(region, margin=CONTEXT_MARGIN)
        crop, camera = perspective_crop(panorama.rgb, lon, lat, fov, config.tile_size)
        inside, _ = perspective_crop(region, lon, lat, fov, config.tile_size, interp="nearest")
        x, y, w, h = cv2.boundingRect(inside.astype(np.uint8))
        box = np.array([x, y, x + w, y + h], np.float64)
        mask = sam.masks_for_boxes(model, crop, box[None])[0]
        pasted, _ = paste_to_equirect(mask, camera, pano_height=H, interp="nearest")
        out.append(dataclasses.replace(inst, mask=pasted & region))
    return out


def run(state, ctx) -> dict:
    """Stage function: detect and mask the objects when the inputs name none, else SAM
    for each box prompt (one that fails fails alone)."""
    if state.inputs.instances:
        return segment_stage.run(state, ctx, segmenter=functools.partial(sam_boxes, on=ctx.device))
    found, warnings = detect_instances(
        state.inputs.panorama.rgb,
        ctx.config.segment,
        ctx.config.inputs.min_mask_pixels,
        ctx.config.inputs.max_instances,
        ctx.check_cancel,
        on=ctx.device,
    )
    if not found:
        raise Pano3DError(
            "grounded-sam found no object in the panorama; give masks or boxes, add labels "
            "(segment.labels) or lower segment.box_threshold"
        )
    inputs = dataclasses.replace(state.inputs, instances=found, warnings=[*state.inputs.warnings, *warnings])
    return {"inputs": inputs, "objects": {i.name: ObjectResult(i.name, i.label) for i in found}}


def check_detector(folder: Path, on: torch.device | str = "cpu") -> None:
    """Loads Grounding DINO and its tokenizer from `folder` on device `on` (``pano3d
    models``, a worker's warm-up; `pipeline.registry.ModelWeights.check`)."""
    weights = dataclasses.replace(GROUNDING_DINO, path=str(folder))
    loading.load_model(weights, DETECTOR_CLASS, on)
    loading.load_tokenizer(weights)


def check_sam(folder: Path, on: torch.device | str = "cpu") -> None:
    """Loads SAM from `folder` on device `on` (as `check_detector`)."""
    loading.load_model(dataclasses.replace(SAM, path=str(folder)), SAM_CLASS, on)
