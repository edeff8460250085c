"""Validation shared by every input format: fit masks to the panorama, drop empty and
tiny instances, make names safe and unique, enforce the instance limit.

Rules (documented behaviour):
- a mask of another size than the (H, 2H) panorama, but 2:1 within the aspect
  tolerance, is resized with nearest-neighbour (one warning per size); other sizes are
  an error;
- a mask (or box prompt) with fewer than `min_mask_pixels` pixels is skipped: a warning,
  an entry in `skipped`, and its pixels stay background;
- names are reduced to [A-Za-z0-9_.-] (they become file names), with a warning;
- duplicate names (compared case-insensitively, as on macOS/Windows file systems) are
  made unique by appending _2, _3, ... to the later ones, with a warning; the label is kept;
- more instances than `max_instances` left after skipping is an error.
"""

from __future__ import annotations

import numpy as np

from pipeline.config import InputConfig
from pipeline.errors import Pano3DError
from pipeline.io.boxes import box_region
from pipeline.io.images import aspect_deviation, resize_nearest
from pipeline.io.names import safe_name
from pipeline.scene import Instance


def _fit_masks(instances: list[Instance], shape: tuple[int, int], tolerance: float) -> tuple[list[Instance], list[str]]:
    H, W = shape
    resized: dict[tuple[int, int], list[str]] = {}
    out = []
    for inst in instances:
        mask = inst.mask
        if mask is not None:
            mask = np.asarray(mask)
            if mask.ndim != 2:
                raise Pano3DError(f"mask of {inst.name!r} has shape {mask.shape}; a mask is one (H, W) channel")
            if mask.shape != (H, W):
                h, w = mask.shape
                if aspect_deviation(h, w) > tolerance:
                    raise Pano3DError(
                        f"mask of {inst.name!r} is {w} x {h} pixels but the panorama is {W} x {H}; "
                        "masks must cover the whole panorama (2:1), at its size or scaled"
                    )
                mask = resize_nearest(mask.astype(bool), H, W)
                resized.setdefault((w, h), []).append(inst.name)
            mask = mask.astype(bool, copy=False)
        out.append(Instance(inst.name, inst.label, mask, inst.box))
    warnings = [
        f"{len(names)} mask(s) of {w} x {h} pixels resized to the panorama's {W} x {H} (nearest): {', '.join(names)}"
        for (w, h), names in resized.items()
    ]
    return out, warnings


def _pixels(inst: Instance, height: int) -> int:
    if inst.mask is not None:
        return int(np.count_nonzero(inst.mask))
    if inst.box is not None:
        return int(np.count_nonzero(box_region(inst.box, height)))
    return 0


def _unique(names: list[str]) -> tuple[list[str], list[str]]:
    taken = {n.lower() for n in names}
    seen: set[str] = set()
    out, warnings = [], []
    for name in names:
        if name.lower() in seen:
            k = 2
            while f"{name}_{k}".lower() in taken:
                k += 1
            new = f"{name}_{k}"
            taken.add(new.lower())
            warnings.append(f"instance name {name!r} is used more than once; this one is renamed {new!r}")
            name = new
        seen.add(name.lower())
        out.append(name)
    return out, warnings


def validate_instances(
    instances: list[Instance], shape: tuple[int, int], config: InputConfig
) -> tuple[list[Instance], list[str], list[tuple[str, str]]]:
    """Apply the module's rules to instances of an (H, 2H) panorama.

    Returns (kept instances with (H, 2H) bool masks or boxes, warnings, skipped (name, reason)).
    Raises Pano3DError for masks that cannot be the panorama's or too many instances.
    """
    instances, warnings = _fit_masks(instances, shape, config.aspect_tolerance)
    renamed = []
    for inst in instances:
        name = safe_name(inst.name)
        if name != inst.name:
            renamed.append(f"{inst.name!r} -> {name!r}")
            inst.name = name
    if renamed:
        warnings.append(
            "instance names may only use letters, digits, '_', '.' and '-' (they become file names); "
            f"renamed {', '.join(renamed)}"
        )
    kept, skipped = [], []
    for inst in instances:
        n = _pixels(inst, shape[0])
        if n < config.min_mask_pixels:
            what = "mask" if inst.mask is not None else "box"
            reason = f"{what} has {n} pixel(s), fewer than inputs.min_mask_pixels = {config.min_mask_pixels}"
            skipped.append((inst.name, reason))
            warnings.append(f"skipped {inst.name!r}: {reason}; its pixels stay part of the background")
        else:
            kept.append(inst)
    if len(kept) > config.max_instances:
        raise Pano3DError(
            f"{len(kept)} instances, more than inputs.max_instances = {config.max_instances}; merge or "
            "drop instances, or raise the limit (e.g. inputs.max_instances=128)"
        )
    names, more = _unique([inst.name for inst in kept])
    for inst, name in zip(kept, names):
        inst.name = name
    return kept, warnings + more, skipped
