"""The one entry point for inputs: a scene folder, or a panorama file with exactly one
mask source (a mask folder, a label map, COCO RLE JSON or box prompts), plus optional
depth; everything validated (pipeline.io.validate) into `SceneInputs`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from pipeline.config import DETECTING_SEGMENTERS, InputConfig
from pipeline.errors import Pano3DError
from pipeline.io.boxes import instances_from_boxes, load_boxes
from pipeline.io.coco import load_coco
from pipeline.io.depth import load_depth
from pipeline.io.images import ImageSource
from pipeline.io.label_map import instances_from_label_map, load_labels_json, read_label_map
from pipeline.io.masks import read_mask_folder
from pipeline.io.panorama import read_panorama
from pipeline.io.scene_folder import scan_scene_folder
from pipeline.io.validate import validate_instances
from pipeline.scene import Instance, SceneInputs

#: The mask sources, by keyword of `load_inputs`.
MASK_SOURCES = ("masks", "label_map", "coco", "boxes")
#: How messages name the inputs (the `names` of `load_inputs`): by default their keywords,
#: which are also the service's form fields; the command line names them by its flags.
INPUT_NAMES: dict[str, str] = {k: k for k in (*MASK_SOURCES, "labels")}
CLI_FLAGS: dict[str, str] = {
    "masks": "--masks",
    "label_map": "--label-map",
    "labels": "--labels",
    "coco": "--coco",
    "boxes": "--boxes",
}


def _one_of(names: Mapping[str, str]) -> str:
    """The mask sources as the caller names them: "a, b, c or d"."""
    sources = [names[k] for k in MASK_SOURCES]
    return ", ".join(sources[:-1]) + " or " + sources[-1]


def _instances(
    kind: str, path: str | Path, labels: str | Path | None, view: str, file_shape: tuple[int, int], height: int
) -> tuple[list[Instance], list[str]]:
    """Instances from one mask source (masks at the source's size; boxes scaled)."""
    if kind == "masks":
        return read_mask_folder(path)
    if kind == "label_map":
        return instances_from_label_map(
            read_label_map(path), load_labels_json(labels) if labels else None, f"label map {path}"
        )
    if kind == "coco":
        return load_coco(path, view), []
    return load_boxes(path, file_shape, height), []


def load_inputs(
    source: ImageSource,
    *,
    masks: str | Path | None = None,
    label_map: str | Path | None = None,
    labels: str | Path | None = None,
    coco: str | Path | None = None,
    boxes: str | Path | None = None,
    depth: str | Path | None = None,
    config: InputConfig | None = None,
    detect: bool = False,
    names: Mapping[str, str] = INPUT_NAMES,
) -> SceneInputs:
    """Load and validate everything a run starts from.

    source: a scene folder (its masks/<view>/, else its boxes.json entry for the view, is
        the mask source unless one of the keywords replaces it; its depth unless `depth`
        is given), or a panorama file
        or its bytes, which needs exactly one of masks (a folder of <instance>.png),
        label_map (with optional `labels` JSON), coco, boxes.
    Returns SceneInputs whose panorama is (H, 2H, 3) uint8 (depth (H, 2H) float32 m when
    given) and whose instances have (H, 2H) bool masks, or boxes with mask None (box
    prompts; the segment stage makes their masks).
    detect: the segment backend finds the objects (`SegmentConfig.detects`), so a
    panorama (or scene folder) without any mask source is loaded with no instance.
    names: what the caller calls the mask sources and `labels` (INPUT_NAMES, or the CLI's
        CLI_FLAGS), so that messages name what the user can give.
    Raises Pano3DError with what is wrong and what to do, for every bad input.
    """
    config = config or InputConfig()
    given = {
        k: v for k, v in (("masks", masks), ("label_map", label_map), ("coco", coco), ("boxes", boxes)) if v is not None
    }
    if labels is not None and label_map is None:
        raise Pano3DError(
            f"a labels JSON names the ids of a label map; add {names['label_map']} or drop {names['labels']}"
        )
    if len(given) > 1:
        raise Pano3DError(f"several mask sources given ({', '.join(names[k] for k in given)}); give exactly one")
    warnings: list[str] = []
    gt = None
    folder_boxes: dict | None = None  # the scene folder's boxes.json entry for its view
    where = ""
    pano_source: ImageSource
    if not isinstance(source, (bytes, bytearray, memoryview)) and Path(source).is_dir():
        folder = scan_scene_folder(source, _one_of(names))
        warnings += folder.warnings
        pano_source, view, gt = folder.panorama, folder.view, folder.gt
        depth = depth if depth is not None else folder.depth
        if given:
            warnings.append(f"using {names[next(iter(given))]} instead of the scene folder's masks")
        elif folder.masks is not None:
            given = {"masks": folder.masks}
        elif folder.boxes is not None:
            folder_boxes, where = folder.boxes, f"boxes JSON {folder.root / 'boxes.json'}, view '{view}'"
        elif not detect:
            raise Pano3DError(
                f"scene folder {source} has no masks/{view}/ folder and no boxes.json entry for '{view}'; add one "
                f"PNG per instance there (or box prompts in boxes.json keyed by view), or give {_one_of(names)}"
            )
    else:
        if not given and not detect:
            raise Pano3DError(
                f"a panorama needs its instances: give one of {_one_of(names)} (or pass a scene folder), "
                f"or let a detecting segmenter find them (segment.backend={DETECTING_SEGMENTERS[0]}, docs/models.md)"
            )
        pano_source, view = source, None
    panorama, file_shape, more = read_panorama(pano_source, aspect_tolerance=config.aspect_tolerance, name=view)
    warnings += more
    H, W = panorama.height, panorama.width
    if depth is not None:
        panorama.depth, more = load_depth(depth, (H, W), aspect_tolerance=config.aspect_tolerance)
        warnings += more
    instances: list[Instance] = []
    skipped: list[tuple[str, str]] = []
    found: list[Instance] | None = None
    if given:  # else the scene folder's boxes, or the segment stage finds the instances
        kind, path = next(iter(given.items()))
        found, more = _instances(kind, path, labels, panorama.name, file_shape, H)
        warnings += more
    elif folder_boxes is not None:
        found = instances_from_boxes(folder_boxes, file_shape, H, where)
    if found is not None:
        instances, more, skipped = validate_instances(found, (H, W), config)
        warnings += more
    camera_height = gt.get("camera_height") if gt else None
    return SceneInputs(
        panorama=panorama,
        instances=instances,
        camera_height=float(camera_height) if isinstance(camera_height, (int, float)) else None,
        gt=gt,
        warnings=warnings,
        skipped=skipped,
    )


def load_scene_folder(path: str | Path, config: InputConfig | None = None) -> SceneInputs:
    """A scene folder (conventions section 7) alone: `load_inputs(path, config=config)`."""
    if not Path(path).is_dir():
        raise Pano3DError(f"scene folder {path} does not exist or is not a folder; check the path")
    return load_inputs(path, config=config)
