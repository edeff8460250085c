"""Multi-view registration benchmark (issue 24): two panoramas of one room, no poses.

    python bench/multiview_bench.py [--count 20] [--seed 0] [--size 512] [--scenes DIR] [--no-write]

Rooms: `pano3d synth --count N --seed S --views 2 --size H` (written to DIR, default
out/multiview_bench, and reused when already there). Each pair goes through
`pipeline.multiview.register.register_pair` with the cameras' true heights (gt.json),
the way a run with known camera heights registers; the estimate is compared with
poses.json: rotation error (deg, the angle of R_est^T R_true), translation error (cm,
|c_est - c_true|). A pair the registration refuses counts as a miss with its message.
Acceptance (issue 24): within 2 deg and 5 cm on at least 18 of 20. Results replace the
"## Multi-view registration (issue 24)" section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.errors import Pano3DError
from pipeline.eval.benchmark import write_doc_section

REPO = Path(__file__).resolve().parents[1]
SECTION = "## Multi-view registration (issue 24)"
ROT_DEG, TRANS_CM = 2.0, 5.0


def pose_errors(est: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error cm) of two (4, 4) camera-to-world poses."""
    # |R_a - R_b|_F = 2 sqrt(2) sin(angle / 2): exact for small angles, unlike acos of the trace
    chord = float(np.linalg.norm(est[:3, :3] - true[:3, :3])) / (2.0 * math.sqrt(2.0))
    rot = math.degrees(2.0 * math.asin(min(1.0, chord)))
    return rot, 100.0 * float(np.linalg.norm(est[:3, 3] - true[:3, 3]))


def score_scene(folder: Path) -> dict:
    from pipeline.multiview.register import register_pair

    gt = json.loads((folder / "gt.json").read_text())
    poses = json.loads((folder / "poses.json").read_text())
    names = sorted(gt["views"])[:2]
    rgb = [np.asarray(Image.open(folder / gt["views"][v]["panorama"]).convert("RGB")) for v in names]
    heights = [gt["views"][v]["camera_height"] for v in names]
    true = np.linalg.inv(np.asarray(poses[names[0]])) @ np.asarray(poses[names[1]])
    row = {
        "scene": folder.name,
        "room_type": gt["room_type"],
        "baseline_m": round(float(np.linalg.norm(true[:3, 3])), 3),
    }
    t = time.perf_counter()
    try:
        reg = register_pair(rgb[0], rgb[1], heights[0], heights[1], names=(names[0], names[1]))
    except Pano3DError as exc:
        return row | {"ok": False, "error": str(exc).split(". Give the poses")[0], "seconds": time.perf_counter() - t}
    rot, trans = pose_errors(reg.c2w, true)
    return row | {
        "ok": rot <= ROT_DEG and trans <= TRANS_CM,
        "rot_deg": rot,
        "trans_cm": trans,
        "inliers": reg.inliers,
        "floor_points": reg.floor_points,
        "scale_source": reg.scale_source,
        "confidence": reg.confidence,
        "seconds": time.perf_counter() - t,
    }


def _table(rows: list[dict], args, load: str) -> str:
    ok = sum(r["ok"] for r in rows)
    lines = [
        SECTION,
        "",
        f"`python bench/multiview_bench.py --count {args.count} --seed {args.seed} --size {args.size}`: "
        f"{args.count} synthetic rooms (`pano3d synth --views 2`, {args.size} x {2 * args.size}), the second "
        "panorama registered to the first from the images alone (SIFT on perspective tiles, upright "
        "3-point RANSAC, guided matching, floor-sweep scale; the true camera heights given). "
        f"{platform.machine()}, {os.cpu_count()} cores, load average {load}.",
        "",
        f"**Within {ROT_DEG:g} deg and {TRANS_CM:g} cm: {ok} / {len(rows)}** (acceptance: 18 / 20).",
        "",
        "| scene | room | baseline m | rotation deg | translation cm | inliers | scale | floor pts | confidence | s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "rot_deg" in r:
            cells = (
                f"{r['rot_deg']:.3f} | {r['trans_cm']:.2f} | {r['inliers']} | {r['scale_source']} | "
                f"{r['floor_points']} | {r['confidence']:.2f}"
            )
        else:
            cells = f"refused: {r['error']} | | | | | "
        lines.append(f"| {r['scene']} | {r['room_type']} | {r['baseline_m']:.2f} | {cells} | {r['seconds']:.1f} |")
    done = [r for r in rows if "rot_deg" in r]
    if done:
        lines += [
            "",
            f"Median over the registered pairs: rotation {np.median([r['rot_deg'] for r in done]):.3f} deg, "
            f"translation {np.median([r['trans_cm'] for r in done]):.2f} cm; "
            f"{np.mean([r['seconds'] for r in rows]):.1f} s per pair.",
        ]
    lines += [
        "",
        "The scale is as good as the camera heights: a height off by x % puts the baseline off by about x %. "
        "Registration without any metric input (heights from the floor prior, corrected by the fused objects' "
        'sizes) and the fused scenes\' IoU-B: "Fused scenes (issue 24)" below.',
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--scenes", type=Path, default=REPO / "out" / "multiview_bench")
    ap.add_argument("--jobs", type=int, default=None, help="processes generating the rooms")
    ap.add_argument("--no-write", action="store_true", help="print only; leave docs/benchmarks.md alone")
    args = ap.parse_args(argv)
    folders = [args.scenes / f"scene_{i:04d}" for i in range(args.count)]
    if not all((f / "poses.json").is_file() for f in folders):
        from pipeline.commands.synth import write_scene_set

        write_scene_set(args.seed, args.count, args.scenes, jobs=args.jobs, size=args.size, views=2)
    rows = []
    for f in folders:
        rows.append(score_scene(f))
        r = rows[-1]
        what = f"rot {r['rot_deg']:.3f} deg, trans {r['trans_cm']:.2f} cm" if "rot_deg" in r else r["error"]
        print(f"{f.name}: {'ok ' if r['ok'] else 'MISS'} {what} ({r['seconds']:.1f} s)", flush=True)
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    text = _table(rows, args, load)
    print(text)
    (args.scenes / "results.json").write_text(json.dumps(rows, indent=1) + "\n")
    if not args.no_write:
        write_doc_section(REPO / "docs" / "benchmarks.md", SECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
