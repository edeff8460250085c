"""Perspective-crop benchmark: our `perspective_crop` vs `py360convert.e2p`.

A 2048 x 4096 RGB panorama to 518 x 518 and 1024 x 1024 crops, median of repeated
runs with a different view each run (no caching). py360convert is timed twice: as a
plain install runs it (its NumPy/SciPy sampler) and with its optional OpenCV sampler,
which it uses whenever OpenCV is importable. Both produce the same sample directions
as ours (f2 = 2 atan(tan(fov/2) (w-1)/w), see tests/test_geometry_crop.py).

    python bench/crop_bench.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time

import numpy as np
import py360convert
import py360convert.utils as p360_utils

from pipeline.geometry import perspective_crop


def _views(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(-180, 180)), float(rng.uniform(-45, 45)), float(rng.uniform(40, 100))) for _ in range(n)]


def _median_ms(fn, views) -> float:
    times = []
    for v in views:
        t = time.perf_counter()
        fn(*v)
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    pano = (np.random.default_rng(0).random((2048, 4096, 3)) * 255).astype(np.uint8)
    cv2_module = p360_utils.cv2
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, numpy {np.__version__}")
    print(f"{'crop':>10} {'ours ms':>9} {'p360 ms':>9} {'ratio':>7} {'p360+cv2 ms':>12} {'ratio':>7}")
    for size in (518, 1024):
        views = _views(args.repeats, seed=size)
        ours = _median_ms(lambda lo, la, f: perspective_crop(pano, lo, la, f, size), views)

        def theirs(lo, la, f):
            f2 = math.degrees(2 * math.atan(math.tan(math.radians(f) / 2) * (size - 1) / size))
            py360convert.e2p(pano, fov_deg=f2, u_deg=lo, v_deg=la, out_hw=(size, size))

        try:
            p360_utils.cv2 = None
            plain = _median_ms(theirs, views[: max(3, args.repeats // 3)])
        finally:
            p360_utils.cv2 = cv2_module
        accel = _median_ms(theirs, views)
        print(f"{size:>5}x{size:<4} {ours:9.2f} {plain:9.2f} {plain / ours:6.1f}x {accel:12.2f} {accel / ours:6.1f}x")


if __name__ == "__main__":
    main()
