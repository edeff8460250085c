"""Instance masks as COCO run-length-encoded JSON, in the two shapes tools write:

- a COCO annotations file: ``{"images": [...], "annotations": [{"image_id", "category_id",
  "segmentation": {"size": [h, w], "counts": ...}}, ...], "categories": [{"id", "name"}]}``;
  label = the category's name (``object`` without categories); names <label>_<k>
  numbered per label in annotation order. With annotations for several images, those of
  the image whose file name has the panorama's stem are used.
- a list of SAM-style records (SamAutomaticMaskGenerator with output_mode="coco_rle"):
  ``[{"segmentation": {...}, "label"?: str, "name"?: str, ...}]``; other keys (area, bbox,
  scores) are ignored. Without label and name: label ``object``.

Counts may be compressed strings or lists (see pipeline.io.rle).
"""

from __future__ import annotations

import json
from pathlib import Path, PurePath
from typing import Any

from pipeline.errors import Pano3DError
from pipeline.io.names import label_from_name, numbered_names
from pipeline.io.rle import decode_rle
from pipeline.scene import Instance


def _text(value: Any) -> str | None:
    """A stripped non-empty string, else None (absent or unusable JSON values)."""
    return value.strip() if isinstance(value, str) and value.strip() else None


def _pick_image(data: dict, annotations: list[dict], view: str, where: str) -> list[dict]:
    """The annotations of the panorama's image when the file covers several images."""
    image_ids = {a.get("image_id") for a in annotations}
    if len(image_ids) <= 1:
        return annotations
    stems = {
        img.get("id"): PurePath(str(img.get("file_name", ""))).stem
        for img in data.get("images", [])
        if isinstance(img, dict)
    }
    chosen = [i for i in image_ids if stems.get(i) == view]
    if len(chosen) != 1:
        raise Pano3DError(
            f"{where} has annotations for {len(image_ids)} images and none (or several) named "
            f"'{view}'; keep only this panorama's annotations, or name its image entry after the "
            "panorama file"
        )
    return [a for a in annotations if a.get("image_id") == chosen[0]]


def _records(data: Any, view: str, where: str) -> list[tuple[Any, Any, Any]]:
    """(segmentation, name, label) per annotation of either JSON shape."""
    if isinstance(data, dict) and isinstance(data.get("annotations"), list):
        annotations = [a for a in data["annotations"] if isinstance(a, dict)]
        categories = {c.get("id"): c.get("name") for c in data.get("categories", []) if isinstance(c, dict)}
        return [
            (a.get("segmentation"), None, categories.get(a.get("category_id")))
            for a in _pick_image(data, annotations, view, where)
        ]
    if isinstance(data, list) and all(isinstance(r, dict) for r in data):
        return [(r.get("segmentation"), r.get("name"), r.get("label")) for r in data]
    raise Pano3DError(
        f'{where} is neither a COCO annotations file (an object with "annotations") nor a list of '
        'SAM records with "segmentation"; export COCO JSON with RLE masks'
    )


def instances_from_coco(data: Any, view: str = "pano", where: str = "COCO JSON") -> list[Instance]:
    """Instances (masks at the RLE's size) from parsed COCO / SAM JSON; see the module docstring."""
    records = _records(data, view, where)
    if not records:
        raise Pano3DError(f"{where} has no annotation for this panorama; add one RLE mask per object")
    masks = [decode_rle(seg, f"{where} annotation {i}") for i, (seg, _, _) in enumerate(records)]
    names = [_text(name) for _, name, _ in records]
    labels = [
        _text(label) or (label_from_name(name) if name else "object") for (_, _, label), name in zip(records, names)
    ]
    unnamed = [i for i, name in enumerate(names) if name is None]
    numbered = dict(zip(unnamed, numbered_names([labels[i] for i in unnamed])))
    return [
        Instance(name=n if n is not None else numbered[i], label=lb, mask=m)
        for i, (n, lb, m) in enumerate(zip(names, labels, masks))
    ]


def load_coco(path: str | Path, view: str = "pano") -> list[Instance]:
    """Read a COCO annotations file or SAM records JSON; `view` is the panorama's stem."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise Pano3DError(f"COCO JSON {path} does not exist; check the path") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise Pano3DError(f"COCO JSON {path} is not valid JSON ({exc}); fix or re-export it") from None
    return instances_from_coco(data, view, f"COCO JSON {path}")
