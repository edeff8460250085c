"""Binary instance masks as image files: one file per instance, > 127 is inside.

Colour masks count a pixel as inside when its brightest channel is > 127; with an alpha
channel the pixel must also be opaque (alpha > 127). 16-bit masks are compared at the
same relative level (> 127/255 of full scale).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import Pano3DError
from pipeline.io.images import decode_image
from pipeline.io.names import label_from_name
from pipeline.scene import Instance

#: Extensions read as mask files in a mask folder (conventions section 7 uses PNG).
MASK_SUFFIXES = (".png",)


def read_mask(path: str | Path) -> np.ndarray:
    """(h, w) bool mask of a mask image, at the file's own size."""
    img = decode_image(path, "mask")
    if not (img.dtype == np.uint8 or img.dtype == np.uint16):
        raise Pano3DError(f"mask {path} has {img.dtype} pixels; save masks as 8-bit PNG (255 inside, 0 outside)")
    level = 127 if img.dtype == np.uint8 else 127 * 257
    if img.ndim == 2:
        return img > level
    colour = img[..., :3] if img.shape[2] in (3, 4) else img[..., :1]
    inside = colour.max(axis=2) > level
    if img.shape[2] in (2, 4):
        inside &= img[..., -1] > level
    return inside


def read_mask_folder(folder: str | Path) -> tuple[list[Instance], list[str]]:
    """One Instance per mask file of `folder`, in sorted name order: name = file stem,
    label = the stem without a trailing _<n>. Other files are listed in a warning."""
    folder = Path(folder)
    if not folder.is_dir():
        raise Pano3DError(
            f"mask folder {folder} does not exist or is not a folder; give a folder with one PNG "
            "per instance (255 inside)"
        )
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    masks = [p for p in files if p.suffix.lower() in MASK_SUFFIXES]
    others = [p.name for p in files if p.suffix.lower() not in MASK_SUFFIXES]
    warnings = [f"ignored {len(others)} non-PNG file(s) in {folder}: {', '.join(others)}"] if others else []
    if not masks:
        raise Pano3DError(
            f"mask folder {folder} holds no PNG masks; put one <instance>.png per object in it (255 inside, 0 outside)"
        )
    return [Instance(name=p.stem, label=label_from_name(p.stem), mask=read_mask(p)) for p in masks], warnings
