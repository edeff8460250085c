"""Removing the objects from a panorama (paper section 3.3: LaMa; here classical ones on
the CPU, and Big-LaMa where its checkpoint is installed).

An inpainter maps (rgb (H, 2H, 3) uint8, hole (H, 2H) bool, surfaces (H, 2H) int or
None) to the filled (H, 2H, 3) uint8 panorama; `surfaces` labels each pixel with the
room surface behind it (`surfaces.layout_depth`), for inpainters that use the room's
structure. `INPAINTERS` maps the `background.inpaint` names to them.

The classical ones fill at a working resolution on a panorama padded across the seam
(its columns wrap, so a hole on the seam is filled from both sides), then upsample
the fill and blend it into the full-resolution panorama inside the hole only:

- `opencv`: OpenCV's Telea (fast marching) or Navier-Stokes inpainting.
- `lama`: Big-LaMa (`models.generation.lama`, on the run's `device`), on the panorama
  padded as a sphere (`sphere_pad`: across the seam and over the poles), its pole caps
  filled again on perspective tiles.
- `structured`: each surface (floor, ceiling, every wall) is filled from its own
  visible pixels only, by a push-pull interpolation (a normalised image pyramid), so
  the floor never bleeds up a wall and a wall's colour and shading carry across the
  hole. Pixels the layout cannot label fall back to Telea.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from pipeline.errors import Pano3DError

Inpainter = Callable[[np.ndarray, np.ndarray, "np.ndarray | None"], np.ndarray]

#: Share of the width padded on either side so fills wrap across the seam.
WRAP_PAD = 0.125
#: Telea / Navier-Stokes neighbourhood radius, working-resolution pixels.
RADIUS = 3
#: Width (full-resolution pixels, per 512 rows) of the soft edge of the blend.
FEATHER = 1.5


def sphere_pad(a: np.ndarray, top: int, bottom: int, left: int, right: int) -> np.ndarray:
    """An (H, 2H, ...) equirectangular array padded as the sphere it maps: `left` and
    `right` columns wrap across the seam, and the `top` (`bottom`) rows continue over the
    north (south) pole, where row -1-k at column u is row k at column u + W/2 (at most H
    rows each)."""
    half = a.shape[1] // 2
    over_north = np.roll(a[:top][::-1], half, axis=1)
    over_south = np.roll(a[a.shape[0] - bottom :][::-1], half, axis=1)
    rows = np.concatenate([over_north, a, over_south], axis=0)
    return np.concatenate([rows[:, rows.shape[1] - left :], rows, rows[:, :right]], axis=1)


def resize(a: np.ndarray, height: int, interpolation: int) -> np.ndarray:
    if a.shape[0] == height:
        return a
    return cv2.resize(a, (2 * height, height), interpolation=interpolation)


def blend(rgb: np.ndarray, fill: np.ndarray, hole: np.ndarray) -> np.ndarray:
    """The full-resolution panorama with `fill` (any resolution, upsampled) inside the
    hole, edges softened over FEATHER pixels; pixels outside the hole keep their value
    except within that soft edge."""
    H = rgb.shape[0]
    up = resize(fill, H, cv2.INTER_LINEAR).astype(np.float32)
    sigma = FEATHER * H / 512.0
    alpha = np.clip(2.0 * cv2.GaussianBlur(hole.astype(np.float32), (0, 0), sigma), 0.0, 1.0)
    alpha = np.where(hole, alpha, 0.0)[..., None]
    out = alpha * up + (1.0 - alpha) * rgb.astype(np.float32)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _telea(small: np.ndarray, hole: np.ndarray, flags: int) -> np.ndarray:
    pad = max(1, int(small.shape[1] * WRAP_PAD))
    filled = cv2.inpaint(
        sphere_pad(small, 0, 0, pad, pad), sphere_pad(hole.astype(np.uint8), 0, 0, pad, pad), RADIUS, flags
    )
    return filled[:, pad:-pad]


def push_pull(image: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(h, w, C) float image with every pixel replaced where `known` (h, w) is False by
    a normalised-pyramid interpolation of the known pixels (coarser levels fill what
    finer ones cannot reach); known pixels keep their value."""
    levels: list[tuple[np.ndarray, np.ndarray]] = [(image * known[..., None], known.astype(np.float32))]
    while min(levels[-1][1].shape) > 1 and (levels[-1][1] <= 1e-6).any():
        v, w = levels[-1]
        size = (max(1, v.shape[1] // 2), max(1, v.shape[0] // 2))
        levels.append(
            (
                cv2.resize(v, size, interpolation=cv2.INTER_AREA).reshape(size[1], size[0], -1),
                cv2.resize(w, size, interpolation=cv2.INTER_AREA),
            )
        )
    v, w = levels[-1]
    # The coarsest level may still have empty cells (a 1-pixel-high pyramid top): they
    # take the mean of the known pixels.
    mean = v.reshape(-1, v.shape[-1]).sum(axis=0) / max(float(w.sum()), 1e-6)
    estimate = np.where((w > 1e-6)[..., None], v / np.maximum(w, 1e-6)[..., None], mean)
    for v, w in reversed(levels[:-1]):
        up = cv2.resize(estimate, (w.shape[1], w.shape[0]), interpolation=cv2.INTER_LINEAR)
        up = up.reshape(w.shape[0], w.shape[1], -1)
        # Where a level has enough support it speaks for itself, else the coarser estimate.
        trust = np.clip(w, 0.0, 1.0)[..., None]
        estimate = trust * v / np.maximum(w, 1e-6)[..., None] + (1.0 - trust) * up
    return np.where(known[..., None], image, estimate)


def inpaint_opencv(
    rgb: np.ndarray, hole: np.ndarray, surfaces: np.ndarray | None, *, height: int = 256, method: str = "telea"
) -> np.ndarray:
    """`opencv` inpainter (Telea, or Navier-Stokes with method="ns") at working height."""
    flags = {"telea": cv2.INPAINT_TELEA, "ns": cv2.INPAINT_NS}.get(method)
    if flags is None:
        raise Pano3DError(f"unknown OpenCV inpainting method {method!r}; use telea or ns")
    h = min(height, rgb.shape[0])
    small = resize(rgb, h, cv2.INTER_AREA)
    small_hole = resize(hole.astype(np.float32), h, cv2.INTER_AREA) > 0
    return blend(rgb, _telea(small, small_hole, flags), hole)


def inpaint_structured(
    rgb: np.ndarray, hole: np.ndarray, surfaces: np.ndarray | None, *, height: int = 256
) -> np.ndarray:
    """`structured` inpainter: each room surface filled from itself (module docstring)."""
    if surfaces is None:
        raise Pano3DError(
            "background.inpaint=structured needs the room layout; use a layout backend that "
            "gives one, or background.inpaint=opencv"
        )
    h = min(height, rgb.shape[0])
    small = resize(rgb, h, cv2.INTER_AREA).astype(np.float32)
    small_hole = resize(hole.astype(np.float32), h, cv2.INTER_AREA) > 0
    labels = resize(surfaces.astype(np.int32), h, cv2.INTER_NEAREST)
    pad = max(1, int(small.shape[1] * WRAP_PAD))
    img, holes, lab = (sphere_pad(a, 0, 0, pad, pad) for a in (small, small_hole, labels))
    out = img.copy()
    for s in np.unique(lab[holes]):
        region = lab == s
        target = holes & region
        known = region & ~holes
        if not known.any():
            continue
        out[target] = push_pull(img, known)[target]
    unfilled = holes & ~np.isin(lab, np.unique(lab[~holes]))
    filled = out[:, pad:-pad]
    if unfilled.any():
        # A surface hidden entirely (no visible pixel of its own): smooth fill from around.
        filled = _telea(np.clip(filled, 0, 255).astype(np.uint8), unfilled[:, pad:-pad], cv2.INPAINT_TELEA)
    return blend(rgb, np.clip(filled, 0, 255).astype(np.uint8), hole)


def inpaint_lama(
    rgb: np.ndarray, hole: np.ndarray, surfaces: np.ndarray | None, *, height: int = 256, device: str = "auto"
) -> np.ndarray:
    """`lama` inpainter: Big-LaMa from `$PANO3D_MODELS_DIR` (`pipeline.backends.LAMA_INPAINT`,
    reached through the registry and imported only when chosen) on the `device` setting's
    torch device."""
    from pipeline import registry
    from pipeline.backends import LAMA_INPAINT

    run = registry.import_attr(LAMA_INPAINT)
    return run(rgb, hole, surfaces, height=height, device=device)


INPAINTERS: dict[str, Callable[..., np.ndarray]] = {
    "opencv": inpaint_opencv,
    "structured": inpaint_structured,
    "lama": inpaint_lama,
}


def inpaint(
    rgb: np.ndarray,
    hole: np.ndarray,
    surfaces: np.ndarray | None = None,
    *,
    backend: str = "structured",
    height: int = 256,
    method: str = "telea",
    device: str = "auto",
) -> np.ndarray:
    """Fill `hole` ((H, 2H) bool, already dilated) in the (H, 2H, 3) uint8 panorama with
    the named backend at working height `height`; method: telea or ns (opencv only);
    device: the run's `device` setting (lama only: the others run on the CPU)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[1] != 2 * rgb.shape[0] or rgb.dtype != np.uint8:
        raise Pano3DError(f"panorama to inpaint must be (H, 2H, 3) uint8, got {rgb.shape} {rgb.dtype}")
    hole = np.asarray(hole, bool)
    if hole.shape != rgb.shape[:2]:
        raise Pano3DError(f"inpainting mask of shape {hole.shape} does not match the panorama's {rgb.shape[:2]}")
    if backend not in INPAINTERS:
        raise Pano3DError(f"unknown inpainting backend {backend!r}; use one of {', '.join(INPAINTERS)}")
    if not hole.any():
        return rgb.copy()
    if backend == "opencv":
        return inpaint_opencv(rgb, hole, surfaces, height=height, method=method)
    if backend == "lama":
        return inpaint_lama(rgb, hole, surfaces, height=height, device=device)
    return INPAINTERS[backend](rgb, hole, surfaces, height=height)
