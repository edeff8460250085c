"""Perspective crops of an equirectangular panorama and their inverse (conventions
sections 2-3).

Crops are sampled straight from the full-resolution panorama with ``cv2.remap``:
horizontal wrap across the seam (BORDER_WRAP) and rows clamped at the poles, for any
number of channels and dtypes (uint8/uint16/float32/bool). Masks use nearest.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.errors import Pano3DError
from pipeline.geometry.camera import PinholeCamera, look_rotation
from pipeline.geometry.equirect import TWO_PI, pixel_grid_lonlat, wrap_lon

_INTERP = {"nearest": cv2.INTER_NEAREST, "bilinear": cv2.INTER_LINEAR, "bicubic": cv2.INTER_CUBIC}

#: Field-of-view bounds of a crop, degrees (conventions section 3).
MIN_FOV_DEG = 20.0
MAX_FOV_DEG = 120.0


def _interp_flag(interp: str) -> int:
    try:
        return _INTERP[interp]
    except KeyError:
        raise ValueError(f"interp must be one of {sorted(_INTERP)}, got {interp!r}") from None


def _as_remappable(img: np.ndarray) -> tuple[np.ndarray, np.dtype]:
    """cv2.remap takes uint8/uint16/int16/float32/float64; map bool through uint8."""
    img = np.asarray(img)
    if img.dtype == np.bool_:
        return img.view(np.uint8), img.dtype
    if img.dtype in (np.uint8, np.uint16, np.int16, np.float32, np.float64):
        return img, img.dtype
    return img.astype(np.float32), img.dtype


def _remap(img: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, flag: int, border: int) -> np.ndarray:
    src, dtype = _as_remappable(img)
    squeeze = False
    if src.ndim == 3 and src.shape[2] == 1:
        src, squeeze = src[..., 0], True
    out = cv2.remap(np.ascontiguousarray(src), map_x, map_y, flag, borderMode=border)
    if squeeze:
        out = out[..., None]
    if dtype == np.bool_:
        return out.astype(bool)
    return out.astype(dtype, copy=False)


def _check_pano(pano: np.ndarray) -> tuple[int, int]:
    if pano.ndim not in (2, 3):
        raise ValueError(f"panorama must be (H, W) or (H, W, C), got shape {pano.shape}")
    H, W = pano.shape[:2]
    if W != 2 * H:
        raise ValueError(f"panorama must be H x 2H (equirectangular), got {H} x {W}; resample it first")
    return H, W


def perspective_crop(
    pano: np.ndarray,
    lon_deg: float,
    lat_deg: float,
    fov_deg: float,
    out_hw: int | tuple[int, int],
    interp: str = "bilinear",
) -> tuple[np.ndarray, PinholeCamera]:
    """Pinhole view Pi_persp(lon, lat, fov) of a panorama.

    Args:
        pano: (H, 2H) or (H, 2H, C) panorama of any supported dtype.
        lon_deg, lat_deg: viewing direction in degrees (conventions section 2).
        fov_deg: horizontal field of view of the crop, degrees.
        out_hw: crop size as (height, width), or one int for a square crop.
        interp: "bilinear" (images, depth), "nearest" (masks, label maps) or "bicubic".

    Returns:
        The crop, (h, w[, C]) with the panorama's dtype, and its `PinholeCamera`
        (centred at the world origin, c2w with no roll).
    """
    (crop,), cam = perspective_crops([(pano, interp)], lon_deg, lat_deg, fov_deg, out_hw)
    return crop, cam


def perspective_crops(
    panos: Sequence[tuple[np.ndarray, str]],
    lon_deg: float,
    lat_deg: float,
    fov_deg: float,
    out_hw: int | tuple[int, int],
) -> tuple[list[np.ndarray], PinholeCamera]:
    """The same pinhole view of several panoramas (an image, its masks, its depth), each
    given as (panorama, interp) as in `perspective_crop`: the crops in that order and the
    view's camera. The sample map, most of a crop's cost, is computed once per panorama
    height instead of once per panorama."""
    h, w = (out_hw, out_hw) if isinstance(out_hw, int) else out_hw
    cam = PinholeCamera.look(lon_deg, lat_deg, fov_deg, w, h)
    maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    crops = []
    for pano, interp in panos:
        H, _ = _check_pano(pano)
        flag = _interp_flag(interp)
        if H not in maps:
            maps[H] = crop_sample_map(cam, H)
        crops.append(_remap(pano, *maps[H], flag, cv2.BORDER_WRAP))
    return crops, cam


#: Largest step (output pixels) of the grid on which a crop's sample map is evaluated
#: exactly; the actual step shrinks with the panorama-to-crop pixel ratio (see below).
_MAP_STEP = 8
#: Bound on the map's bilinear interpolation error, panorama pixels.
_MAP_TOL_PX = 0.01
#: Crops whose view comes closer than this to a pole (beyond their half diagonal) use
#: the exact per-pixel map, since longitude is singular at the poles.
_POLE_GUARD_DEG = 10.0


def crop_sample_map(camera: PinholeCamera, pano_height: int) -> tuple[np.ndarray, np.ndarray]:
    """Panorama sampling coordinates (array-index convention) of every crop pixel centre.

    Returns float32 (h, w) maps for ``cv2.remap``: x in [0, W) (wrap across the seam
    is the sampler's job), y clamped to [0, H-1] (replicate at the poles).

    For a no-roll camera the longitude relative to the view direction is
    atan2(x, y sin(phi) + cos(phi)) in tangent-plane coordinates (x, y): smooth and
    seam-free unless a pole is in view. There the map is evaluated exactly on a
    coarse grid (every `_MAP_STEP` pixels, one sample beyond each border) and
    upsampled bilinearly; the interpolation error is below 0.005 px for any crop up to
    120 deg (tested), far under the sampler's own 1/32 px quantisation. Views near a
    pole use the exact per-pixel map.
    """
    H = pano_height
    W = 2 * H
    w, h = camera.width, camera.height
    K = camera.K
    R = camera.c2w[:3, :3]
    theta = math.atan2(R[0, 2], R[1, 2])
    phi = math.asin(float(np.clip(R[2, 2], -1.0, 1.0)))
    tx = max(abs(K[0, 2]), abs(w - K[0, 2])) / K[0, 0]
    ty = max(abs(K[1, 2]), abs(h - K[1, 2])) / K[1, 1]
    half_diag = math.degrees(math.atan(math.hypot(tx, ty)))
    rolled = abs(R[2, 0]) > 1e-9
    near_pole = 90.0 - abs(math.degrees(phi)) < half_diag + _POLE_GUARD_DEG
    # Bilinear interpolation of a smooth map on a step-s grid errs by about
    # s^2/8 * |d2 map / d pixel^2|; the map's curvature is (W / 2 pi) / f^2 times a
    # factor that grows like 1 / cos^2 of the steepest latitude in view.
    lat_max = min(abs(math.degrees(phi)) + half_diag, 89.0)
    curvature = (W / TWO_PI) / K[0, 0] ** 2 * 2.0 / math.cos(math.radians(lat_max)) ** 2
    s = min(_MAP_STEP, int(math.sqrt(8.0 * _MAP_TOL_PX / curvature)))
    if rolled:
        i = (np.arange(w, dtype=np.float64) + 0.5 - K[0, 2]) / K[0, 0]
        j = (np.arange(h, dtype=np.float64) + 0.5 - K[1, 2]) / K[1, 1]
        d = np.stack(np.broadcast_arrays(i[None, :], j[:, None], 1.0), axis=-1) @ R.T
        lon = np.arctan2(d[..., 0], d[..., 1])
        lat = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
    elif near_pole or s < 2 or min(w, h) < 4 * s:
        # exact, per pixel, in the separable no-roll form (float32: 1e-7 rad is far below a pixel)
        x = ((np.arange(w, dtype=np.float64) + 0.5 - K[0, 2]) / K[0, 0]).astype(np.float32)[None, :]
        j = (np.arange(h, dtype=np.float64) + 0.5 - K[1, 2]) / K[1, 1]
        a = (j * math.sin(phi) + math.cos(phi)).astype(np.float32)[:, None]
        b = (math.sin(phi) - j * math.cos(phi)).astype(np.float32)[:, None]
        lon = np.arctan2(x, a) + np.float32(theta)
        lat = np.arctan2(b, np.hypot(x, a))
    else:
        nx, ny = -(-w // s), -(-h // s)
        # coarse sample k sits at the centre of output block k: pixel k*s + (s-1)/2
        ci = (np.arange(-1, nx + 1) * s + (s - 1) / 2.0 + 0.5 - K[0, 2]) / K[0, 0]
        cj = (np.arange(-1, ny + 1) * s + (s - 1) / 2.0 + 0.5 - K[1, 2]) / K[1, 1]
        x = ci[None, :]
        a = cj[:, None] * math.sin(phi) + math.cos(phi)
        b = math.sin(phi) - cj[:, None] * math.cos(phi)
        lon_rel = np.arctan2(x, a)
        lat_c = np.arctan2(b, np.hypot(x, a))
        # cv2.resize (half-pixel centres) maps fine index X to coarse (X + 0.5)/s - 0.5,
        # so fine index X is output pixel X - s.
        size = ((nx + 2) * s, (ny + 2) * s)
        lon = cv2.resize(lon_rel.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)[s : s + h, s : s + w] + theta
        lat = cv2.resize(lat_c.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)[s : s + h, s : s + w]
    lon = lon.astype(np.float32, copy=False)
    lat = lat.astype(np.float32, copy=False)
    map_x = np.mod(lon * np.float32(W / TWO_PI) + np.float32(W / 2.0 - 0.5), np.float32(W))
    # Clamping rows to [0, H-1] is exactly replicate-border sampling at the poles.
    map_y = np.clip(np.float32(H / 2.0 - 0.5) - lat * np.float32(H / math.pi), 0.0, np.float32(H - 1))
    return map_x, map_y


def _footprint_box(camera: PinholeCamera, H: int) -> tuple[np.ndarray, np.ndarray]:
    """Panorama columns (wrapped, may be all) and rows that a pinhole view can cover."""
    W = 2 * H
    n = 64
    t = np.linspace(0.0, 1.0, n)
    w, h = camera.width, camera.height
    edge = np.concatenate(
        [
            np.stack([t * w, np.zeros(n)], 1),
            np.stack([t * w, np.full(n, h)], 1),
            np.stack([np.zeros(n), t * h], 1),
            np.stack([np.full(n, w), t * h], 1),
        ]
    )
    K = camera.K
    rays = np.stack([(edge[:, 0] - K[0, 2]) / K[0, 0], (edge[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(edge))], 1)
    d = rays @ camera.c2w[:3, :3].T
    lon = np.arctan2(d[:, 0], d[:, 1])
    lat = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    lat_lo, lat_hi = lat.min(), lat.max()
    full_lon = False
    for sign in (1.0, -1.0):
        uv, z = camera.project(np.array([[0.0, 0.0, sign]]) + camera.center)
        if z[0] > 0 and 0 <= uv[0, 0] <= w and 0 <= uv[0, 1] <= h:
            full_lon = True
            lat_lo, lat_hi = (lat_lo, math.pi / 2) if sign > 0 else (-math.pi / 2, lat_hi)
    z_axis = camera.c2w[:3, 2]
    lon_c = math.atan2(z_axis[0], z_axis[1])
    rel = wrap_lon(lon - lon_c)
    if rel.max() > 0.9 * math.pi or rel.min() < -0.9 * math.pi:
        full_lon = True
    pad = 2
    v0 = max(int(math.floor((0.5 - lat_hi / math.pi) * H)) - pad, 0)
    v1 = min(int(math.ceil((0.5 - lat_lo / math.pi) * H)) + pad, H)
    rows = np.arange(v0, v1)
    if full_lon:
        return np.arange(W), rows
    u0 = int(math.floor(((lon_c + rel.min()) / TWO_PI + 0.5) * W)) - pad
    u1 = int(math.ceil(((lon_c + rel.max()) / TWO_PI + 0.5) * W)) + pad
    cols = np.mod(np.arange(u0, u1), W)
    return np.unique(cols) if u1 - u0 >= W else cols, rows


def paste_to_equirect(
    image: np.ndarray,
    camera: PinholeCamera,
    pano_height: int | None = None,
    canvas: np.ndarray | None = None,
    interp: str = "bilinear",
) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `perspective_crop`: resample a pinhole image into an equirect canvas.

    Args:
        image: (h, w[, C]) image seen by `camera` (any supported dtype).
        camera: the pinhole camera of `image` (rotation used; its position is ignored,
            since a panorama records directions only).
        pano_height: H of the output canvas (H x 2H); required without `canvas`.
        canvas: optional (H, 2H[, C]) panorama to paste into (copied, not modified).
        interp: "bilinear" or "nearest" (masks).

    Returns:
        The canvas with the image inside its footprint, and the (H, 2H) bool footprint
        (panorama pixels whose centre ray lands inside the image, in front of the camera).
    """
    if camera.width != image.shape[1] or camera.height != image.shape[0]:
        raise ValueError(f"image is {image.shape[:2]}, camera is {camera.height} x {camera.width}")
    if canvas is None:
        if pano_height is None:
            raise ValueError("give pano_height or canvas")
        canvas = np.zeros((pano_height, 2 * pano_height) + image.shape[2:], dtype=image.dtype)
    else:
        canvas = np.array(canvas, copy=True)
        if canvas.shape[2:] != image.shape[2:]:
            raise ValueError(f"canvas channels {canvas.shape[2:]} differ from image channels {image.shape[2:]}")
    H, W = _check_pano(canvas)
    cols, rows = _footprint_box(camera, H)
    lon_all, lat_all = pixel_grid_lonlat(H)
    lon = lon_all[cols][None, :]
    lat = lat_all[rows][:, None]
    cl = np.cos(lat)
    d = np.stack(np.broadcast_arrays(cl * np.sin(lon), cl * np.cos(lon), np.sin(lat)), axis=-1)
    p = d @ camera.c2w[:3, :3]  # world -> camera rotation (R^T d, row-vector form)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = p[..., 0] / z * camera.K[0, 0] + camera.K[0, 2]
        y = p[..., 1] / z * camera.K[1, 1] + camera.K[1, 2]
    inside = (z > 0) & (x >= 0) & (x <= camera.width) & (y >= 0) & (y <= camera.height)
    map_x = np.where(inside, x - 0.5, -10).astype(np.float32)
    map_y = np.where(inside, y - 0.5, -10).astype(np.float32)
    patch = _remap(image, map_x, map_y, _interp_flag(interp), cv2.BORDER_REPLICATE)
    footprint = np.zeros((H, W), dtype=bool)
    sub = canvas[rows[:, None], cols[None, :]]
    sub[inside] = patch[inside]
    canvas[rows[:, None], cols[None, :]] = sub
    fp = footprint[rows[:, None], cols[None, :]]
    fp[inside] = True
    footprint[rows[:, None], cols[None, :]] = fp
    return canvas, footprint


def crop_for_mask(
    mask: np.ndarray, margin: float = 0.1, min_fov_deg: float = MIN_FOV_DEG, max_fov_deg: float = MAX_FOV_DEG
) -> tuple[float, float, float]:
    """Crop parameters (lon_deg, lat_deg, fov_deg) for a square crop around a panorama mask.

    The direction centres the mask: first the solid-angle-weighted mean of its pixel
    directions (a circular mean in longitude, so seam-crossing masks work), then
    re-centred on the middle of its extent in the crop's tangent plane. The fov is the
    smallest that contains every mask pixel centre's direction projected into that
    camera, its half-extent (in the tangent plane) enlarged by `margin`, clamped to
    [min_fov_deg, max_fov_deg].

    Raises:
        Pano3DError: the mask is empty, or wider than `max_fov_deg` after centring.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise Pano3DError(f"a mask must be a single-channel (H, W) image, got shape {mask.shape}")
    H, W = mask.shape
    if W != 2 * H:
        raise Pano3DError(f"a panorama mask must be H x 2H, got {H} x {W}; resize it to the panorama size")
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        raise Pano3DError("the mask is empty (no pixel set); give at least one pixel per instance or drop it")
    lon_c, lat_c = pixel_grid_lonlat(H)
    lon, lat = lon_c[cols], lat_c[rows]
    cl = np.cos(lat)
    d = np.stack([cl * np.sin(lon), cl * np.cos(lon), np.sin(lat)], axis=1)
    centre = (d * cl[:, None]).sum(axis=0)
    if np.linalg.norm(centre) < 1e-9 * rows.size:
        raise Pano3DError(
            "the mask surrounds the camera (its directions average to nothing); "
            f"objects wider than {max_fov_deg:.0f} deg cannot be cropped - split the mask"
        )
    centre /= np.linalg.norm(centre)
    # `held`: the last centre every pixel lies in front of. A re-centring step driven by
    # pixels far off the axis (their tangents are huge) can overshoot; it is then undone.
    held = None
    for _ in range(4):
        R = look_rotation(*_angles(centre))
        p = d @ R
        if np.any(p[:, 2] <= 1e-6):
            break
        held = centre
        x = p[:, 0] / p[:, 2]
        y = p[:, 1] / p[:, 2]
        xc, yc = 0.5 * (x.min() + x.max()), 0.5 * (y.min() + y.max())
        if abs(xc) < 1e-9 and abs(yc) < 1e-9:
            break
        c = R @ np.array([xc, yc, 1.0])
        centre = c / np.linalg.norm(c)
    # Final extent from the final camera, so coverage holds exactly for what we return.
    p = d @ look_rotation(*_angles(centre))
    if np.any(p[:, 2] <= 1e-6):
        if held is None:
            raise Pano3DError(_too_wide(_span_about(p), max_fov_deg))
        centre = held
        p = d @ look_rotation(*_angles(centre))
    theta, phi = _angles(centre)
    half = max(np.abs(p[:, 0] / p[:, 2]).max(), np.abs(p[:, 1] / p[:, 2]).max())
    need = math.degrees(2.0 * math.atan(half))
    if need > max_fov_deg:
        raise Pano3DError(_too_wide(need, max_fov_deg))
    fov = math.degrees(2.0 * math.atan(half * (1.0 + margin)))
    fov = min(max(fov, min_fov_deg), max_fov_deg)
    return math.degrees(theta), math.degrees(phi), fov


def _angles(direction: np.ndarray) -> tuple[float, float]:
    """(lon, lat) radians of a (3,) unit direction."""
    return math.atan2(direction[0], direction[1]), math.asin(float(np.clip(direction[2], -1.0, 1.0)))


def _span_about(p: np.ndarray) -> float:
    """Angular width (degrees) about the crop's axis of (N, 3) unit directions in its
    camera frame (z forward), for a mask no pinhole crop can hold (some direction is 90
    degrees or more off the axis): twice the largest angle off it."""
    return 2.0 * math.degrees(math.acos(float(np.clip(p[:, 2].min(), -1.0, 1.0))))


def _too_wide(need: float, limit: float) -> str:
    return (
        f"the mask spans {need:.0f} deg after centring, more than the {limit:.0f} deg a crop can hold; "
        "split it into several instances (e.g. one per wall section) or drop it"
    )
