"""Local features of a panorama as unit bearing vectors, and their matches.

An equirectangular image stretches everything away from the horizon, which local
detectors are not invariant to, so features are found on perspective tiles
(conventions section 3: Pi_persp, no roll) that cover the sphere: a ring on the
horizon, rings looking up and down, and the two poles. A tile keeps only the
keypoints whose direction is nearer its own axis than any other tile's (a Voronoi
partition of the sphere), so overlapping tiles give each direction once. The tiles'
focal length is the panorama's pixels per radian times `oversample`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.geometry.crop import perspective_crop
from pipeline.geometry.equirect import lonlat_to_direction

#: (latitude deg, tiles in the ring); longitudes are evenly spaced, offset by half a
#: step on the tilted rings so their seams fall between the horizon ring's.
TILE_RINGS = ((0.0, 8), (-50.0, 6), (50.0, 6), (-90.0, 1), (90.0, 1))


@dataclass
class Features:
    """Keypoints of one panorama: (N, 3) unit bearings in its camera frame (world axes
    of a level panorama, conventions section 1) and (N, D) float32 descriptors."""

    bearings: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.bearings)


def tile_axes() -> list[tuple[float, float]]:
    """(lon deg, lat deg) of every tile's viewing direction."""
    out = []
    for lat, n in TILE_RINGS:
        offset = 0.0 if lat == 0.0 else 180.0 / n
        out += [(offset + k * 360.0 / n - 180.0, lat) for k in range(n)]
    return out


def panorama_features(
    rgb: np.ndarray, tile_fov: float, oversample: float, max_per_tile: int, contrast: float
) -> Features:
    """SIFT features of an (H, 2H, 3) uint8 panorama on perspective tiles of `tile_fov`
    degrees; at most `max_per_tile` per tile (the strongest), `contrast` SIFT's
    contrast threshold (indoor plaster and floors need a lower one than OpenCV's 0.04)."""
    H, W = rgb.shape[:2]
    side = int(round(2.0 * oversample * W / (2.0 * math.pi) * math.tan(math.radians(tile_fov) / 2.0)))
    axes = tile_axes()
    dirs = np.stack([lonlat_to_direction(np.radians(lo), np.radians(la)) for lo, la in axes])
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=max_per_tile, contrastThreshold=contrast)  # type: ignore[attr-defined]  # cv2's stubs lack it
    bearings, descs = [], []
    for k, (lon, lat) in enumerate(axes):
        tile, cam = perspective_crop(gray, lon, lat, tile_fov, side, interp="bicubic")
        kps, d = sift.detectAndCompute(tile, None)
        if d is None or not kps:
            continue
        # OpenCV puts pixel i's centre at i; the camera model at i + 0.5.
        px = np.array([kp.pt for kp in kps], np.float64) + 0.5
        rays = np.column_stack([(px - cam.K[[0, 1], [2, 2]]) / cam.K[[0, 1], [0, 1]], np.ones(len(px))])
        b = rays @ cam.c2w[:3, :3].T
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        own = np.argmax(b @ dirs.T, axis=1) == k
        bearings.append(b[own])
        descs.append(d[own])
    if not bearings:
        return Features(np.zeros((0, 3)), np.zeros((0, 128), np.float32))
    return Features(np.concatenate(bearings), np.concatenate(descs).astype(np.float32))


def _root_sift(d: np.ndarray) -> np.ndarray:
    # Hellinger kernel on SIFT histograms: matches more reliably than plain L2.
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d).astype(np.float32)


def match_features(f0: Features, f1: Features, ratio: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours passing Lowe's ratio test both ways: (M, 3) bearings of
    view 0 and (M, 3) of view 1, row i a match; the same for the same inputs and `seed`."""
    if len(f0) < 2 or len(f1) < 2:
        return np.zeros((0, 3)), np.zeros((0, 3))
    d0, d1 = _root_sift(f0.descriptors), _root_sift(f1.descriptors)
    # Randomised kd-trees: exhaustive matching of ~15k x 15k descriptors takes tens of seconds.
    # Their trees draw from OpenCV's per-thread RNG, which whatever ran before in the process
    # (an earlier job of a worker, the other stages) has advanced: seeded, the matches depend
    # on the images alone (a pair registered in a fresh process failed after a fused run).
    cv2.setRNGSeed(seed)
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    fwd = matcher.knnMatch(d0, d1, k=2)
    bwd = matcher.knnMatch(d1, d0, k=2)
    best_back = {m[0].queryIdx: m[0].trainIdx for m in bwd if len(m) == 2 and m[0].distance < ratio * m[1].distance}
    pairs = [
        (m[0].queryIdx, m[0].trainIdx)
        for m in fwd
        if len(m) == 2 and m[0].distance < ratio * m[1].distance and best_back.get(m[0].trainIdx) == m[0].queryIdx
    ]
    if not pairs:
        return np.zeros((0, 3)), np.zeros((0, 3))
    i, j = np.array(pairs).T
    return f0.bearings[i], f1.bearings[j]


#: View-0 features per block of the guided matcher (bounds its (block, N1) matrices).
_GUIDED_BLOCK = 1024


def guided_matches(
    f0: Features, f1: Features, R: np.ndarray, c: np.ndarray, threshold: float, ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """Matches consistent with a pose: (M, 3) bearings of view 0 and of view 1.

    R (3, 3), c (3,): view 1's camera-to-world in view 0's frame (c of any length > 0).
    Each view-0 feature looks for its descriptor's nearest neighbour only among the
    view-1 features within `threshold` radians of its epipolar plane and in front of
    both cameras, and keeps it when it passes the ratio test against the second
    nearest there; a view-1 feature claimed twice keeps its nearest. Repeated textures
    (tiles, planks), which defeat the unguided ratio test, match this way.
    """
    if len(f0) < 2 or len(f1) < 2:
        return np.zeros((0, 3)), np.zeros((0, 3))
    d0, d1 = _root_sift(f0.descriptors), _root_sift(f1.descriptors)
    c = np.asarray(c, np.float64)
    E = np.cross(c, R.T).T  # [c]x R, column by column
    r1 = f1.bearings @ R.T  # view-1 bearings in view 0's axes
    p1 = r1 @ c
    cand_i, cand_j, cand_d = [], [], []
    for s in range(0, len(f0), _GUIDED_BLOCK):
        b0 = f0.bearings[s : s + _GUIDED_BLOCK]
        n = b0 @ E  # (B, 3) epipolar plane normals in view 1: E^T b0
        err = np.abs(n @ f1.bearings.T) / np.linalg.norm(n, axis=1, keepdims=True)
        D = b0 @ r1.T
        p0 = (b0 @ c)[:, None]
        den = np.maximum(1.0 - D * D, 1e-12)
        ok = (err < threshold) & ((p0 - D * p1[None]) / den > 0) & ((D * p0 - p1[None]) / den > 0)
        i, j = np.nonzero(ok)  # the band holds a few per cent of view 1: descriptors only there
        cand_i.append(i + s)
        cand_j.append(j)
        cand_d.append(2.0 - 2.0 * np.einsum("kd,kd->k", d0[i + s], d1[j]))  # squared RootSIFT distance
    i, j, d = np.concatenate(cand_i), np.concatenate(cand_j), np.concatenate(cand_d)
    if len(i) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    order = np.lexsort((d, i))
    i, j, d = i[order], j[order], d[order]
    first = np.nonzero(np.r_[True, i[1:] != i[:-1]])[0]
    has_second = (first + 1 < len(i)) & (i[np.minimum(first + 1, len(i) - 1)] == i[first])
    second_d = np.where(has_second, d[np.minimum(first + 1, len(i) - 1)], np.inf)
    # squared distances: the ratio test on distances is d_1 < ratio^2 d_2 here
    good = first[d[first] < ratio * ratio * second_d]
    keep: dict[int, int] = {}  # index in the second set -> its best match in the first
    for k in good[np.argsort(d[good])]:
        keep.setdefault(int(j[k]), int(i[k]))
    if not keep:
        return np.zeros((0, 3)), np.zeros((0, 3))
    jj, ii = (np.array(x, dtype=np.int64) for x in zip(*sorted(keep.items(), key=lambda kv: kv[1]), strict=True))
    return f0.bearings[ii], f1.bearings[jj]
