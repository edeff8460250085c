"""Upright panoramas: the camera's roll and pitch from the image, and the rotation
that levels the panorama (issue 18).

Frames (conventions section 2): the panorama's own camera frame has +Y at the centre
column, +X a quarter width right of it, +Z up when the camera is level. A tilted
camera's frame is turned from the world by

    C = Rx(pitch) @ Ry(roll)       (camera frame -> world frame, d_world = C d_camera)

pitch > 0 turns the centre column (+Y) up, roll > 0 turns +X down (the panorama's
right side dips). `level` resamples a panorama so that each output pixel looks along
its world direction d, i.e. reads the input at C^T d: the result is the panorama a
level camera would have taken (same yaw: the centre column stays at +Y's heading).

The estimate (`estimate_tilt`): line segments (OpenCV's LSD) on perspective tiles
around the horizon; each segment and the camera span a plane whose normal n is
perpendicular to the segment's 3D direction. Vertical 3D lines all have n
perpendicular to the world's up vector v, so v is the direction least aligned with
the inliers' normals (the smallest eigenvector of sum w n n^T, w the segment's
length), refined with shrinking inlier thresholds from v = +Z. Lines are everywhere
in rooms (door frames, wall corners, furniture), so this holds on real and rendered
rooms alike.

`pole_caps` finds the constant caps some captures leave at the poles (Stanford 2D-3D-S
has black ones): rows whose pixels are all one colour, read from each pole inward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.geometry.crop import perspective_crop
from pipeline.geometry.equirect import direction_to_pixel, pixel_grid_directions

if TYPE_CHECKING:  # pipeline.scene builds on this package
    from pipeline.scene import SceneInputs

#: Perspective tiles: TILE_COUNT around the horizon, each TILE_FOV_DEG wide (they
#: overlap a little), TILE_SIZE pixels square.
TILE_COUNT = 8
TILE_FOV_DEG = 100.0
TILE_SIZE = 320
#: Segments shorter than this share of the tile are ignored (texture, noise).
MIN_SEGMENT = 0.05
#: Inlier thresholds (degrees between a segment's direction and the current up vector),
#: from loose (the largest tilt looked for) to tight.
INLIER_DEG = (25.0, 10.0, 4.0, 2.0, 1.0)
#: Fewest inlier segments for an estimate.
MIN_LINES = 8
#: Tilts up to this (degrees) are left alone: level captures of real rooms measure
#: 0.1-0.7 degrees (lens and stitching, not tilt), and levelling by a wrong half degree
#: would move every wall. Larger tilts are levelled and reported to the user.
LEVEL_MIN_DEG = 1.0
#: Pole caps: a row is constant when the standard deviation of its pixels is below this
#: (0-255 levels); caps hold at most this share of the height.
CAP_STD = 0.5
CAP_MAX_SHARE = 0.25


def rx(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def ry(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def tilt_rotation(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """C (3, 3), camera frame -> world frame, of a camera with this roll and pitch."""
    out: np.ndarray = rx(math.radians(pitch_deg)) @ ry(math.radians(roll_deg))
    return out


def roll_pitch_of_up(up: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) degrees of the camera whose frame sees the world's up vector as
    `up` (3,): up is C^T z = (-cos p sin r, sin p, cos p cos r)."""
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    return math.degrees(math.atan2(-u[0], u[2])), math.degrees(math.asin(np.clip(u[1], -1.0, 1.0)))


@dataclass(frozen=True)
class Tilt:
    """The camera tilt found in a panorama: roll and pitch (degrees), the rotation C
    (3, 3, camera -> world), the inlier segments it rests on, and the total tilt."""

    roll_deg: float
    pitch_deg: float
    lines: int

    @property
    def rotation(self) -> np.ndarray:
        return tilt_rotation(self.roll_deg, self.pitch_deg)

    @property
    def degrees(self) -> float:
        """Angle between the camera's up axis and the world's, degrees."""
        return math.degrees(math.acos(np.clip(self.rotation[2, 2], -1.0, 1.0)))


def segment_normals(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) unit normals (camera frame) of the planes through the camera and each
    line segment found on the horizon tiles, and (N,) their lengths in tile pixels."""
    gray = cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2GRAY)
    lsd = cv2.createLineSegmentDetector()
    normals, lengths = [], []
    for k in range(TILE_COUNT):
        tile, cam = perspective_crop(gray, 360.0 * k / TILE_COUNT - 180.0, 0.0, TILE_FOV_DEG, TILE_SIZE)
        found = lsd.detect(tile)[0]
        if found is None:
            continue
        seg = found.reshape(-1, 4).astype(np.float64)
        length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
        seg, length = seg[length > MIN_SEGMENT * TILE_SIZE], length[length > MIN_SEGMENT * TILE_SIZE]
        if not len(seg):
            continue
        Kinv = np.linalg.inv(cam.K)
        R = cam.c2w[:3, :3]
        # LSD's coordinates put pixel centres at integers; the camera's at + 0.5.
        ends = [
            np.stack([seg[:, i] + 0.5, seg[:, i + 1] + 0.5, np.ones(len(seg))], axis=1) @ Kinv.T @ R.T for i in (0, 2)
        ]
        n = np.cross(ends[0], ends[1])
        normals.append(n / np.linalg.norm(n, axis=1, keepdims=True))
        lengths.append(length)
    if not normals:
        return np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(normals), np.concatenate(lengths)


def estimate_tilt(rgb: np.ndarray) -> Tilt | None:
    """The tilt of an (H, 2H, 3) uint8 panorama (module docstring); None when too few
    vertical lines are seen to tell."""
    normals, weights = segment_normals(rgb)
    up = np.array([0.0, 0.0, 1.0])
    count = 0
    for deg in INLIER_DEG:
        inliers = np.abs(normals @ up) < math.sin(math.radians(deg))
        count = int(inliers.sum())
        if count < MIN_LINES:
            return None
        n, w = normals[inliers], weights[inliers]
        _, vectors = np.linalg.eigh((w[:, None, None] * n[:, :, None] * n[:, None, :]).sum(axis=0))
        up = vectors[:, 0] if vectors[2, 0] > 0 else -vectors[:, 0]
    roll, pitch = roll_pitch_of_up(up)
    return Tilt(roll, pitch, count)


def level(image: np.ndarray, rotation: np.ndarray, interp: str = "bilinear") -> np.ndarray:
    """An (H, 2H[, C]) panorama of a camera turned by `rotation` (C, camera -> world)
    resampled as the level camera's: output pixel direction d reads the input at C^T d.
    interp: "bilinear" (images) or "nearest" (masks, depth: ray lengths do not change
    under a rotation about the camera, but must not be blended across edges)."""
    img = np.asarray(image)
    H = img.shape[0]
    d = pixel_grid_directions(H) @ np.asarray(rotation, np.float64)  # rows: (C^T d)^T = d^T C
    u, v = direction_to_pixel(d, H)
    # One wrapped column on either side so bilinear reads across the seam.
    src = np.concatenate([img[:, -1:], img, img[:, :1]], axis=1)
    map_x = (u - 0.5 + 1.0).astype(np.float32)
    map_y = np.clip(v - 0.5, 0.0, H - 1.0).astype(np.float32)
    flag = cv2.INTER_NEAREST if interp == "nearest" else cv2.INTER_LINEAR
    dtype = img.dtype
    if dtype == np.bool_:
        src = src.astype(np.uint8)
    out = cv2.remap(np.ascontiguousarray(src), map_x, map_y, flag, borderMode=cv2.BORDER_REPLICATE)
    return out.astype(bool) if dtype == np.bool_ else out


def pole_caps(rgb: np.ndarray) -> tuple[int, int]:
    """(top, bottom): rows of constant colour at the top and the bottom of an (H, 2H, 3)
    panorama (module docstring); (0, 0) when it has none."""
    img = np.asarray(rgb, np.float32)
    H = img.shape[0]
    constant = img.std(axis=1).max(axis=-1) < CAP_STD
    limit = int(CAP_MAX_SHARE * H)

    def run(rows: np.ndarray) -> int:
        k = 0
        while k < limit and constant[rows[k]]:
            k += 1
        # A row or two of one colour is any panorama's pole, not a cap.
        return k if k > max(2, H // 100) else 0

    return run(np.arange(H)), run(np.arange(H)[::-1])


def cap_mask(shape: tuple[int, int], caps: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the `pole_caps` rows (top, bottom) of a panorama of this shape."""
    out = np.zeros(shape, bool)
    top, bottom = caps
    out[:top] = True
    if bottom:
        out[-bottom:] = True
    return out


def upright_inputs(inputs: SceneInputs, enabled: bool = True) -> SceneInputs:
    """`SceneInputs` levelled before any stage (module docstring): the tilt estimated
    from the panorama, and when over LEVEL_MIN_DEG the panorama, its depth, masks and
    box prompts' regions resampled as the level camera's, with a warning (a box prompt
    keeps its box as drawn; `Instance.region` holds its levelled pixels, which the
    segment stage uses). Pole caps become
    `Panorama.void`. Returns new inputs whose `upright` records what was found and done."""
    from dataclasses import replace

    pano = inputs.panorama
    caps = pole_caps(pano.rgb)
    void = cap_mask(pano.rgb.shape[:2], caps) if any(caps) else None
    record = {
        "roll_deg": 0.0,
        "pitch_deg": 0.0,
        "rotation": np.eye(3).tolist(),
        "applied": False,
        "lines": 0,
        "pole_caps": list(caps),
    }
    if not enabled:
        record["skipped"] = "inputs.upright is off"
        return replace(inputs, panorama=replace(pano, void=void), upright=record)
    warnings = list(inputs.warnings)
    tilt = estimate_tilt(np.where(void[..., None], 0, pano.rgb).astype(np.uint8) if void is not None else pano.rgb)
    if tilt is None:
        record["skipped"] = "too few vertical lines to measure the tilt"
        warnings.append(
            "the panorama shows too few vertical lines to check that the camera was level; it is used as it is"
        )
        return replace(inputs, panorama=replace(pano, void=void), upright=record, warnings=warnings)
    R = tilt.rotation
    record.update(
        roll_deg=round(tilt.roll_deg, 3), pitch_deg=round(tilt.pitch_deg, 3), rotation=R.tolist(), lines=tilt.lines
    )
    if tilt.degrees <= LEVEL_MIN_DEG:
        return replace(inputs, panorama=replace(pano, void=void), upright=record)
    record["applied"] = True
    warnings.append(
        f"the camera was tilted by {tilt.degrees:.1f} degrees (roll {tilt.roll_deg:+.1f}, pitch "
        f"{tilt.pitch_deg:+.1f}); the panorama, its depth and masks were levelled before "
        "reconstruction (transforms.json upright)"
    )
    depth = None if pano.depth is None else level(pano.depth, R, "nearest")
    levelled = replace(
        pano, rgb=level(pano.rgb, R), depth=depth, void=None if void is None else level(void, R, "nearest")
    )
    from pipeline.io.boxes import box_region

    instances = [
        replace(
            i,
            mask=None if i.mask is None else level(np.asarray(i.mask, bool), R, "nearest"),
            region=None if i.box is None else level(box_region(i.box, pano.height), R, "nearest"),
        )
        for i in inputs.instances
    ]
    return replace(inputs, panorama=levelled, instances=instances, upright=record, warnings=warnings)
