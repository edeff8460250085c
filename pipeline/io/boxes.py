"""Box prompts in the authors' boxes.json format: ``{instance: [x0, y0, x1, y1]}``.

Coordinates are continuous panorama pixels (pixel k spans [k, k + 1)), so a box holds
the pixels whose centres lie inside it, and a mask's tight box is
[min col, min row, max col + 1, max row + 1]. x0 > x1 means the box wraps across the
seam: it covers x >= x0 and x <= x1. Rows never wrap (y0 < y1).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.errors import Pano3DError
from pipeline.io.names import label_from_name
from pipeline.scene import Instance

Box = tuple[float, float, float, float]


def box_region(box: Box, height: int) -> np.ndarray:
    """(H, 2H) bool: the panorama pixels whose centres lie in the box (wrapping when x0 > x1)."""
    x0, y0, x1, y1 = box
    c = np.arange(2 * height) + 0.5
    cols = (c >= x0) & (c <= x1) if x0 <= x1 else (c >= x0) | (c <= x1)
    r = np.arange(height) + 0.5
    rows = (r >= y0) & (r <= y1)
    return rows[:, None] & cols[None, :]


def mask_box(mask: np.ndarray) -> Box:
    """Tightest box of an (H, W) mask in the boxes.json convention: the complement of the
    widest run of empty columns, so a mask across the seam gets a wrapping box (x0 > x1)."""
    rows = np.flatnonzero(mask.any(axis=1))
    occupied = mask.any(axis=0)
    if rows.size == 0:
        raise ValueError("the mask is empty")
    W = occupied.size
    y0, y1 = float(rows[0]), float(rows[-1] + 1)
    if occupied.all():
        return 0.0, y0, float(W), y1
    # Rotate so column 0 is occupied: then no run of empty columns wraps around the end.
    start = int(np.flatnonzero(occupied)[0])
    empty = np.roll(~occupied, -start)
    edges = np.diff(np.concatenate([[0], empty.astype(np.int8), [0]]))
    run_starts, run_ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    k = int(np.argmax(run_ends - run_starts))
    gap_start, gap_end = (run_starts[k] + start) % W, (run_ends[k] + start) % W  # [gap_start, gap_end)
    x0, x1 = gap_end, gap_start if gap_start > 0 else W
    return float(x0), y0, float(x1), y1


def _parse_box(name: str, value, width: int, height: int, where: str) -> Box:
    ok = (
        isinstance(value, (list, tuple))
        and len(value) == 4
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    )
    if not ok:
        raise Pano3DError(f"{where}: box of {name!r} is {value!r}; give [x0, y0, x1, y1] in panorama pixels")
    x0, y0, x1, y1 = map(float, value)
    if not (0 <= x0 <= width and 0 <= x1 <= width and 0 <= y0 < y1 <= height) or x0 == x1:
        raise Pano3DError(
            f"{where}: box of {name!r} is {list(value)}, outside the {width} x {height} panorama or "
            f"empty; need 0 <= x <= {width}, 0 <= y0 < y1 <= {height}, x0 != x1 (x0 > x1 wraps "
            "across the seam)"
        )
    return x0, y0, x1, y1


def instances_from_boxes(data, file_shape: tuple[int, int], height: int, where: str = "boxes JSON") -> list[Instance]:
    """Box-prompt Instances (mask None) from parsed boxes.json.

    file_shape: (h, w) of the panorama file the boxes were drawn on; height: H of the
    loaded (H, 2H) panorama. Boxes are scaled from the first to the second, so they
    stay right when the panorama was resampled to exact 2:1.
    """
    if not isinstance(data, dict) or not data:
        raise Pano3DError(f'{where} must be a non-empty object {{"instance": [x0, y0, x1, y1], ...}}')
    h, w = file_shape
    sx, sy = 2 * height / w, height / h
    instances = []
    for name, value in data.items():
        x0, y0, x1, y1 = _parse_box(name, value, w, h, where)
        instances.append(Instance(name=name, label=label_from_name(name), box=(x0 * sx, y0 * sy, x1 * sx, y1 * sy)))
    return instances


def load_boxes(path: str | Path, file_shape: tuple[int, int], height: int) -> list[Instance]:
    """Read boxes.json; see `instances_from_boxes`."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise Pano3DError(f"boxes JSON {path} does not exist; check the path") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise Pano3DError(f"boxes JSON {path} is not valid JSON ({exc}); fix the file") from None
    return instances_from_boxes(data, file_shape, height, f"boxes JSON {path}")


def load_view_boxes(path: str | Path, views: Sequence[str]) -> dict[str, dict]:
    """A scene folder's boxes.json: box prompts per view, {view: {instance: [x0, y0, x1,
    y1]}} in that view's panorama pixels, checked to name only the folder's `views`
    (its panoramas' stems). Each entry is parsed by `instances_from_boxes` later, once
    the view's panorama size is known."""
    try:
        data = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise Pano3DError(f"boxes JSON {path} is not valid JSON ({exc}); fix the file") from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise Pano3DError(
            f'boxes JSON {path} of a scene folder is keyed by view: {{"{views[0]}": '
            '{"chair_1": [x0, y0, x1, y1]}, ...}'
        )
    unknown = sorted(set(data) - set(views))
    if unknown:
        raise Pano3DError(
            f"boxes JSON {path} names views {', '.join(unknown)} that panoramas/ does not hold "
            f"(views: {', '.join(views)})"
        )
    return data
