"""A panorama-sized instance label map (8/16-bit PNG, 0 = background, k > 0 = instance k)
with an optional labels JSON naming the ids.

The labels JSON maps ids (as strings) to either a label or a name and label:

    {"1": "chair", "2": "chair", "3": "table"}                  -> chair_0, chair_1, table_0
    {"1": {"name": "chair_left", "label": "chair"}, "2": {"name": "lamp_3"}}

With only a label, names are <label>_<k> numbered per label in id order; with only a
name, the label is the name without a trailing _<n>. Ids missing from the JSON (and
every id without a JSON) get label "object" and name object_<id>.

Label maps are read with Pillow rather than OpenCV because Pillow keeps a palette
image's indices (OpenCV would expand them to colours).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from pipeline.errors import Pano3DError
from pipeline.io.names import label_from_name, numbered_names
from pipeline.scene import Instance

#: (name or None, label or None) per id.
LabelEntry = tuple[str | None, str | None]


def read_label_map(path: str | Path) -> np.ndarray:
    """(h, w) int64 instance ids of a label map image (0 = background)."""
    try:
        with Image.open(path) as im:
            mode = im.mode
            arr = np.array(im)
    except FileNotFoundError:
        raise Pano3DError(f"label map {path} does not exist; check the path") from None
    except (UnidentifiedImageError, OSError) as exc:
        raise Pano3DError(
            f"label map {path} is not a readable image ({exc}); save it as an 8- or 16-bit "
            "single-channel PNG (0 = background)"
        ) from None
    if arr.ndim == 3:
        if not all(np.array_equal(arr[..., 0], arr[..., c]) for c in range(1, min(arr.shape[2], 3))):
            raise Pano3DError(
                f"label map {path} is a colour image ({mode}); a label map must be a single-channel "
                "8/16-bit PNG whose value is the instance id (0 = background), not colour-coded"
            )
        arr = arr[..., 0]
    if not np.issubdtype(arr.dtype, np.integer):
        raise Pano3DError(
            f"label map {path} has {arr.dtype} values; instance ids must be integers in an 8- or 16-bit PNG"
        )
    arr = arr.astype(np.int64)
    if arr.min() < 0:
        raise Pano3DError(f"label map {path} has negative ids; use 0 for background and 1, 2, ... for instances")
    return arr


def _entry(key: str, value, path) -> tuple[int, LabelEntry]:
    try:
        k = int(key)
    except ValueError:
        raise Pano3DError(
            f"labels JSON {path}: key {key!r} is not an instance id; keys are the label map's "
            'values as strings, e.g. "1"'
        ) from None
    if isinstance(value, str) and value.strip():
        return k, (None, value.strip())
    if isinstance(value, dict) and set(value) <= {"name", "label"} and value:
        name, label = value.get("name"), value.get("label")
        if all(v is None or (isinstance(v, str) and v.strip()) for v in (name, label)):
            return k, (name.strip() if name else None, label.strip() if label else None)
    raise Pano3DError(
        f'labels JSON {path}: id {key} has {value!r}; give a label ("chair") or {{"name": "chair_1", "label": "chair"}}'
    )


def load_labels_json(path: str | Path) -> dict[int, LabelEntry]:
    """Parse a labels JSON (either form of the module docstring) into id -> (name, label)."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise Pano3DError(f"labels JSON {path} does not exist; check the path") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise Pano3DError(f"labels JSON {path} is not valid JSON ({exc}); fix the file") from None
    if not isinstance(data, dict):
        raise Pano3DError(f'labels JSON {path} must be an object mapping ids to labels, e.g. {{"1": "chair"}}')
    return dict(_entry(k, v, path) for k, v in data.items())


def instances_from_label_map(
    ids: np.ndarray, labels: dict[int, LabelEntry] | None = None, where: str = "label map"
) -> tuple[list[Instance], list[str]]:
    """One Instance per non-zero id of an (h, w) id map, in id order (masks at the map's size)."""
    present = [int(k) for k in np.unique(ids) if k != 0]
    if not present:
        raise Pano3DError(f"{where} has no instance (every pixel is 0); mark each object with its own id 1, 2, ...")
    labels = labels or {}
    warnings = []
    unused = sorted(set(labels) - set(present))
    if unused:
        warnings.append(f"labels JSON names id(s) {', '.join(map(str, unused))} that {where} does not contain; ignored")
    missing = [k for k in present if k not in labels] if labels else []
    if missing:
        warnings.append(
            f"{where} id(s) {', '.join(map(str, missing))} have no entry in the labels JSON; labelled 'object'"
        )
    entries = {k: labels.get(k, (f"object_{k}", "object")) for k in present}
    # Ids with a label but no name are numbered per label, in id order.
    unnamed = [k for k in present if entries[k][0] is None]
    auto = dict(zip(unnamed, numbered_names([entries[k][1] or "object" for k in unnamed])))
    instances = []
    for k in present:
        name, label = entries[k]
        name = name or auto[k]
        instances.append(Instance(name=name, label=label or label_from_name(name), mask=ids == k))
    return instances, warnings
