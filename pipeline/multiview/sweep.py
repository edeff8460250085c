"""Metric baseline length by a floor-plane sweep: dense, for floors whose texture
repeats (tiles) or is too faint for matched features.

With the level relative pose known up to the baseline length s (R, unit c) and the
camera heights h0, h1, the floor seen by view 0 is metric (the point along b0 with
b0z < 0 lies at h0 / -b0z), so for each s it predicts where view 1 sees it, and the
other way round. The s whose predictions agree best with the images is the baseline
length: a zero-mean correlation of high-passed grey levels (robust to the two views'
different shading), summed over both directions, maximised on a log grid and then on
a finer one around the best. Furniture standing on the floor, seen steeply, does not
obey the floor warp and only lowers the correlation everywhere.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from pipeline.geometry.equirect import direction_to_pixel, pixel_grid_directions

#: Floor pixels are taken between these latitudes (deg): below the horizon far enough
#: for the floor distance to be well posed, above the nadir's resampling blur.
LAT_RANGE_DEG = (-80.0, -12.0)
#: Strongest-gradient pixels kept per view as sweep samples.
SAMPLES = 20000
#: High-pass: grey level minus its Gaussian blur of this sigma (panorama pixels at H = 512).
SIGMA_512 = 2.0
#: Coarse log grid (relative step) and the fine one around the coarse optimum.
COARSE_STEP, FINE_STEP, FINE_SPAN = 0.02, 0.002, 0.04


def _high_pass(rgb: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    sigma = SIGMA_512 * rgb.shape[0] / 512.0
    return g - cv2.GaussianBlur(g, (0, 0), sigma)


def _samples(hp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) unit bearings and (K,) high-passed values of the strongest floor-band pixels."""
    H = hp.shape[0]
    d = pixel_grid_directions(H)
    lat = np.degrees(np.arcsin(d[..., 2]))
    band = (lat > LAT_RANGE_DEG[0]) & (lat < LAT_RANGE_DEG[1])
    mag = np.abs(hp)
    mag[~band] = -1.0
    flat = mag.ravel()
    k = min(SAMPLES, int(band.sum()))
    idx = np.argpartition(-flat, k - 1)[:k]
    return d.reshape(-1, 3)[idx], hp.ravel()[idx]


def _sample(img: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Bilinear values of an (H, 2H) image along (K, 3) directions (wrapping at the seam)."""
    H = img.shape[0]
    u, v = direction_to_pixel(dirs, H)
    x = (u - 0.5).astype(np.float32).reshape(1, -1)
    y = np.clip(v - 0.5, 0, H - 1).astype(np.float32).reshape(1, -1)
    return cv2.remap(img, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).ravel()


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else 0.0


def sweep_scale(
    rgb0: np.ndarray,
    rgb1: np.ndarray,
    R: np.ndarray,
    c: np.ndarray,
    h0: float,
    h1: float | None,
    s_range: tuple[float, float] = (0.2, 12.0),
) -> tuple[float, float]:
    """Baseline length (m) of the level pose (R (3, 3), unit c (3,)) of view 1 in view 0's
    frame from two (H, 2H, 3) uint8 panoramas, cameras h0, h1 m above the floor (h1 None:
    not known, h0 + s cz for each s, both cameras being level); and the best correlation
    (in [-1, 1], the sweep's evidence)."""
    hp0, hp1 = _high_pass(rgb0), _high_pass(rgb1)
    d0, v0 = _samples(hp0)
    d1, v1 = _samples(hp1)
    X0 = d0 * (h0 / -d0[:, 2])[:, None]  # view 0's floor, view 0's frame

    def floor1(h: float) -> np.ndarray:  # view 1's floor, view 0's axes, from camera 1
        return (d1 * (h / -d1[:, 2])[:, None]) @ R.T

    X1 = None if h1 is None else floor1(h1)

    def score(s: float) -> float:
        h = h0 + s * float(c[2])
        if X1 is None and h <= 0:  # camera 1 at or below the floor
            return -2.0
        to1 = (X0 - s * c) @ R  # view 0's floor points in view 1's frame
        to0 = (floor1(h) if X1 is None else X1) + s * c
        return _corr(v0, _sample(hp1, to1)) + _corr(v1, _sample(hp0, to0))

    coarse = np.exp(np.arange(math.log(s_range[0]), math.log(s_range[1]), COARSE_STEP))
    best = float(coarse[int(np.argmax([score(s) for s in coarse]))])
    fine = best * np.exp(np.arange(-FINE_SPAN, FINE_SPAN + 1e-9, FINE_STEP))
    scores = np.array([score(s) for s in fine])
    k = int(np.argmax(scores))
    s = float(fine[k])
    if 0 < k < len(fine) - 1:  # parabola through the peak and its neighbours, in log s
        a, b, cc = scores[k - 1], scores[k], scores[k + 1]
        den = a - 2 * b + cc
        if den < 0:
            s *= math.exp(0.5 * (a - cc) / den * FINE_STEP)
    return s, float(scores[k]) / 2.0
