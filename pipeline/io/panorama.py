"""Loading the input panorama: any readable image -> RGB uint8, exactly H x 2H.

Conversions (documented for users in the error-free path):
- 16-bit integer images: v8 = round(v16 / 257), the exact rescale of 0..65535 to 0..255.
- float images (EXR, Radiance HDR) are linear light: clipped to [0, 1] (with a warning
  when more than 1 % of the pixels were brighter), then sRGB-encoded.
- greyscale is replicated to three channels; alpha is dropped (a warning says so when
  some pixels were not opaque, since their stored colour is what gets used).
- aspect within the tolerance of 2:1 (default 1 %): resampled to exactly 2:1, keeping
  the height (width = 2H) with INTER_AREA when it shrinks and INTER_LINEAR when it
  grows, e.g. 1183 x 591 -> 1182 x 591; outside the tolerance: an error.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import Pano3DError
from pipeline.io.images import ImageSource, aspect_deviation, decode_image, source_name
from pipeline.scene import Panorama

#: Smallest panorama height accepted: below this no object is more than a few pixels.
MIN_HEIGHT = 32
#: Share of over-bright pixels of a float image above which clipping is reported.
_CLIP_REPORT = 0.01


def _srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1)."""
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1.0 / 2.4) - 0.055)


def to_rgb8(img: np.ndarray, name: str) -> tuple[np.ndarray, list[str]]:
    """(H, W[, C]) uint8/uint16/float image -> ((H, W, 3) uint8 RGB, warnings); see the
    module docstring for the conversion rules."""
    warnings: list[str] = []
    if img.ndim == 2:
        img = img[..., None]
    channels = img.shape[2]
    if channels in (2, 4):
        alpha = img[..., -1]
        opaque = {np.dtype(np.uint8): 255, np.dtype(np.uint16): 65535}.get(alpha.dtype, 1.0)
        if np.any(alpha < opaque):
            warnings.append(
                f"panorama {name} has transparent pixels; the alpha channel is ignored and their stored colour is used"
            )
        img = img[..., :-1]
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img), warnings
    if img.dtype == np.uint16:
        return ((img.astype(np.uint32) + 128) // 257).astype(np.uint8), warnings
    if img.dtype in (np.float32, np.float64):
        finite = np.nan_to_num(img.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0)
        bright = float(np.mean(finite.max(axis=2) > 1.0))
        if bright > _CLIP_REPORT:
            warnings.append(
                f"panorama {name}: {bright:.0%} of the pixels are brighter than 1.0 and were clipped; "
                "tone-map the HDR image to 8-bit yourself for better colours"
            )
        rgb = _srgb_encode(np.clip(finite, 0.0, 1.0))
        return np.round(rgb * 255.0).astype(np.uint8), warnings
    raise Pano3DError(f"panorama {name} has {img.dtype} pixels; save it as 8- or 16-bit PNG or JPEG")


def to_equirect(rgb: np.ndarray, name: str, aspect_tolerance: float) -> tuple[np.ndarray, list[str]]:
    """(H, W, 3) image -> ((H, 2H, 3) image, warnings): resampled when W is within
    `aspect_tolerance` of 2H, else an error naming the size and what is needed."""
    h, w = rgb.shape[:2]
    if h < MIN_HEIGHT:
        raise Pano3DError(f"panorama {name} is {w} x {h} pixels; give at least {2 * MIN_HEIGHT} x {MIN_HEIGHT}")
    if w == 2 * h:
        return rgb, []
    dev = aspect_deviation(h, w)
    if dev > aspect_tolerance:
        raise Pano3DError(
            f"panorama {name} is {w} x {h} pixels ({w / h:.3f}:1); an equirectangular 360 x 180 deg panorama "
            f"must be 2:1 (width = 2 x height, within {aspect_tolerance:.0%}), e.g. {2 * h} x {h}; export the "
            "full equirectangular image from your camera or stitcher (cube maps, crops and partial "
            "panoramas are not supported)"
        )
    interp = cv2.INTER_AREA if w > 2 * h else cv2.INTER_LINEAR
    out = cv2.resize(rgb, (2 * h, h), interpolation=interp)
    return out, [f"panorama {name} is {w} x {h} pixels, {dev:.2%} off 2:1; resampled to {2 * h} x {h}"]


def read_panorama(
    source: ImageSource, *, aspect_tolerance: float = 0.01, name: str | None = None
) -> tuple[Panorama, tuple[int, int], list[str]]:
    """`load_panorama`, also returning the file's own (h, w) (box prompts are drawn on it)."""
    label = source_name(source)
    raw = decode_image(source, "panorama")
    rgb, warnings = to_rgb8(raw, label)
    rgb, more = to_equirect(rgb, label, aspect_tolerance)
    view = name or (Path(source).stem if not isinstance(source, (bytes, bytearray, memoryview)) else "pano")
    return Panorama(rgb=rgb, name=view, source=label), raw.shape[:2], warnings + more


def load_panorama(
    source: ImageSource, *, aspect_tolerance: float = 0.01, name: str | None = None
) -> tuple[Panorama, list[str]]:
    """Read a panorama file or upload (JPEG, PNG 8/16-bit, WebP, TIFF, EXR where OpenCV
    has it, HDR) as a `Panorama` with (H, 2H, 3) uint8 RGB.

    name: the view name (default: the file stem, "pano" for bytes).
    Returns the panorama and what was changed, in words for the user.
    """
    panorama, _, warnings = read_panorama(source, aspect_tolerance=aspect_tolerance, name=name)
    return panorama, warnings
