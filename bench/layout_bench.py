"""Layout benchmark (issue 18): the room layout of real panoramas against human layouts.

    python bench/layout_bench.py [--rooms DIR] [--panoramas DIR] [--no-write]

Rooms: every folder of DIR (default ../shared/real) whose gt_real.json has a
`room.polygon` (world x-y metres, our frame), `camera_height` and `room.height`, with
its panorama in panoramas/; plus the bathroom of --panoramas (default
../shared/panoramas) with its PanoAnnotator layout (converted as ../shared/README.md
says) when it is there. Each room is run through the product's layout path (`pipeline.background.
room_layout`: estimate, checks, fallbacks) in two settings:

- `given`: the true camera height given (the layout's shape, as HorizonNet and
  LGT-Net evaluate);
- `image`: the image alone (scale from priors).

Per room and setting: 2D floor IoU, 3D IoU (floor polygon extruded from the floor to
the ceiling, both in the camera's frame), camera-height error, ceiling-height error
(floor to ceiling), the layout's source and the tilt found (each panorama is levelled
first, `pipeline.geometry.upright.upright_inputs`, as the product does). A layout that fails
outright scores IoU 0 and is listed as a failure. Results replace the
"## Layout on real rooms (issue 18)" section of docs/benchmarks.md.

With --tilted N, N synthetic rooms (`pano3d synth`, seed 500 + i, 512 x 1024) rendered
with a random roll and pitch of up to 15 degrees report the tilt found against the
true one; with --twins K, K synthetic rooms and their tilted twins (roll 8, pitch -5)
go through the default pipeline (`Pipeline(PipelineConfig())`, the rooms' own depth
and masks) and report the mean IoU-B of each against gt.json.

The real rooms are for evaluation only (research terms): they are read from
../shared and never copied into the project.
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
from shapely.geometry import Polygon

from pipeline.errors import Pano3DError
from pipeline.eval.benchmark import write_doc_section

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SECTION = "## Layout on real rooms (issue 18)"
SETTINGS = ("given", "image")


def floor_iou(a: np.ndarray, b: np.ndarray) -> float:
    """2D IoU of two (N, 2) floor polygons (invalid ones are repaired by buffer(0))."""
    pa, pb = Polygon(a).buffer(0), Polygon(b).buffer(0)
    union = pa.union(pb).area
    return float(pa.intersection(pb).area / union) if union > 0 else 0.0


def room_iou_3d(
    a: np.ndarray, a_floor: float, a_ceiling: float, b: np.ndarray, b_floor: float, b_ceiling: float
) -> float:
    """3D IoU of two rooms, each an (N, 2) floor polygon extruded from z = floor to
    z = ceiling (metres, camera frame)."""
    pa, pb = Polygon(a).buffer(0), Polygon(b).buffer(0)
    overlap = max(0.0, min(a_ceiling, b_ceiling) - max(a_floor, b_floor))
    inter = pa.intersection(pb).area * overlap
    union = pa.area * (a_ceiling - a_floor) + pb.area * (b_ceiling - b_floor) - inter
    return float(inter / union) if union > 0 else 0.0


def real_rooms(folder: Path):
    """Yield (name, rgb, truth) for each scored room of `folder`; truth: {polygon (N, 2),
    camera_height, ceiling_height} in metres."""
    for d in sorted(p for p in folder.iterdir() if (p / "gt_real.json").is_file()):
        gt = json.loads((d / "gt_real.json").read_text())
        room = gt.get("room") or {}
        if "polygon" not in room or "camera_height" not in gt:
            continue
        images = sorted((d / "panoramas").glob("pano.*"))
        if not images:
            continue
        rgb = np.asarray(Image.open(images[0]).convert("RGB"))
        yield (
            d.name,
            rgb,
            {
                "polygon": np.asarray(room["polygon"], np.float64),
                "camera_height": float(gt["camera_height"]),
                "ceiling_height": float(room["height"]),
            },
        )


def bathroom(folder: Path):
    """(name, rgb, truth) of the PanoAnnotator bathroom, or None when absent."""
    image, annotation = folder / "bathroom_mp3d.png", folder / "bathroom_mp3d.layout.json"
    if not image.is_file() or not annotation.is_file():
        return None
    ann = json.loads(annotation.read_text())
    polygon = np.array([[p["xyz"][0], -p["xyz"][2]] for p in ann["layoutPoints"]["points"]])
    return (
        "bathroom_mp3d",
        np.asarray(Image.open(image).convert("RGB")),
        {"polygon": polygon, "camera_height": float(ann["cameraHeight"]), "ceiling_height": float(ann["layoutHeight"])},
    )


def score(rgb: np.ndarray, truth: dict, setting: str) -> dict:
    """One room in one setting (module docstring)."""
    from pipeline.background import room_layout
    from pipeline.geometry.upright import upright_inputs
    from pipeline.scene import Panorama, SceneInputs

    given = truth["camera_height"] if setting == "given" else None
    t = time.perf_counter()
    # As the product runs: levelled first (the human layouts are in the level frame),
    # pole caps ignored.
    inputs = upright_inputs(SceneInputs(Panorama(rgb), []))
    tilt = math.hypot(inputs.upright["roll_deg"], inputs.upright["pitch_deg"])
    void = [inputs.panorama.void] if inputs.panorama.void is not None else []
    try:
        result = room_layout(inputs.panorama.rgb, void, given)
    except Pano3DError as exc:
        return {
            "iou2d": 0.0,
            "iou3d": 0.0,
            "cam": math.nan,
            "ceil": math.nan,
            "source": "failed",
            "error": str(exc),
            "tilt": tilt,
            "seconds": time.perf_counter() - t,
        }
    lay = result.layout
    h, c = truth["camera_height"], truth["ceiling_height"]
    return {
        "iou2d": floor_iou(lay.polygon, truth["polygon"]),
        "iou3d": room_iou_3d(
            lay.polygon, -lay.camera_height, lay.ceiling_height - lay.camera_height, truth["polygon"], -h, c - h
        ),
        "cam": lay.camera_height - h,
        "ceil": lay.ceiling_height - c,
        "source": lay.source,
        "error": "; ".join(result.warnings),
        "tilt": tilt,
        "corners": len(lay.polygon),
        "seconds": time.perf_counter() - t,
    }


def _deg(value: float) -> str:
    return "-" if not np.isfinite(value) else f"{value:.1f}"


def _mean(rows: list[dict], setting: str, key: str, absolute: bool = False) -> float:
    vals = [r[setting][key] for r in rows if np.isfinite(r[setting][key])]
    vals = [abs(v) for v in vals] if absolute else vals
    return float(np.mean(vals)) if vals else math.nan


def report(all_rows: list[dict], command: str) -> str:
    """The section's Markdown: means over the real rooms (the bathroom, the same
    capture as one MatterportLayout room, is listed on its own line)."""
    rows = [r for r in all_rows if r["room"] != "bathroom_mp3d"]
    failed = {s: [r["room"] for r in rows if r[s]["source"] == "failed"] for s in SETTINGS}
    fell_back = {
        s: [
            f"{r['room']} ({r[s]['source']})"
            for r in rows
            if r[s]["source"] not in ("failed",) and not r[s]["source"].startswith("estimate")
        ]
        for s in SETTINGS
    }
    lines = [
        SECTION,
        "",
        f"`{command}` on {platform.machine()} ({os.cpu_count()} CPUs shared with other jobs, load average "
        f"{os.getloadavg()[0]:.1f} at the end; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}), "
        f"{time.strftime('%Y-%m-%d')}. Rooms: the {len(rows)} real panoramas with human layouts (ZInD, "
        "MatterportLayout; means over these) and the PanoAnnotator bathroom, no object masks; each through "
        "`pipeline.background.room_layout` (estimate, checks, fallbacks).",
        "",
        "| metric | target | true camera height given | image alone |",
        "|---|---|---|---|",
        f"| 2D floor IoU, mean | >= 0.75 / >= 0.65 | {_mean(rows, 'given', 'iou2d'):.3f} | "
        f"{_mean(rows, 'image', 'iou2d'):.3f} |",
        f"| 3D IoU, mean | report | {_mean(rows, 'given', 'iou3d'):.3f} | {_mean(rows, 'image', 'iou3d'):.3f} |",
        f"| camera height error, mean abs | report | (given) | {_mean(rows, 'image', 'cam', True):.3f} m |",
        f"| ceiling height error, mean abs | report | {_mean(rows, 'given', 'ceil', True):.3f} m | "
        f"{_mean(rows, 'image', 'ceil', True):.3f} m |",
        f"| rooms failed outright | 0 | {len(failed['given'])} | {len(failed['image'])} |",
        f"| rooms on a fallback layout | report | {len(fell_back['given'])} | {len(fell_back['image'])} |",
        *[
            f"| bathroom_mp3d, 2D floor IoU (3D IoU) | >= 0.85 | {r['given']['iou2d']:.3f} ({r['given']['iou3d']:.3f}) "
            f"| {r['image']['iou2d']:.3f} ({r['image']['iou3d']:.3f}) |"
            for r in all_rows
            if r["room"] == "bathroom_mp3d"
        ],
        "",
        "Per room (given / image):",
        "",
        "| room | 2D IoU | 3D IoU | camera h err m | ceiling err m | source | tilt deg | corners |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in all_rows:
        g, i = r["given"], r["image"]
        lines.append(
            f"| {r['room']} | {g['iou2d']:.3f} / {i['iou2d']:.3f} | {g['iou3d']:.3f} / {i['iou3d']:.3f} | "
            f"- / {i['cam']:+.3f} | {g['ceil']:+.3f} / {i['ceil']:+.3f} | {g['source']} / {i['source']} | "
            f"{_deg(g['tilt'])} | {g.get('corners', 0)} / {i.get('corners', 0)} |"
        )
    lines += [
        "",
        "Notes:",
        "",
        "- `given` scores the layout's shape (the polygon scaled by the true camera height, as HorizonNet and "
        "LGT-Net evaluate); `image` adds the scale from priors (camera 1.6 +- 0.15 m, ceiling 2.7 +- 0.3 m "
        "with the measured ceiling/camera ratio), so a room whose camera stood lower than 1.6 m (ZInD: "
        "1.435 m) comes out too large.",
        "- No object masks: furniture, cabinets and open doors stand in front of the walls as they would "
        "for a user who gives only boxes. A fallback layout counts with its IoU; `source` says which.",
        "- MatterportLayout sizes are relative (camera normalised to 1.6), so its camera-height errors are not metres.",
    ]
    notes = [f"{r['room']} ({s}): {r[s]['error']}" for r in all_rows for s in SETTINGS if r[s]["error"]]
    if notes:
        lines += ["", "Failures and warnings:", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def tilt_rows(count: int) -> list[dict]:
    """--tilted: per synthetic room the true and found (roll, pitch), degrees."""
    from pipeline.commands.synth import scene_seed
    from pipeline.geometry.upright import estimate_tilt
    from pipeline.synth.scene import generate_scene

    rng = np.random.default_rng(18)
    rows = []
    for i in range(count):
        roll, pitch = (float(x) for x in rng.uniform(-15.0, 15.0, 2))
        scene = generate_scene(scene_seed(500, i), size=512, roll=roll, pitch=pitch)
        tilt = estimate_tilt(scene.rgb)
        found = (tilt.roll_deg, tilt.pitch_deg) if tilt is not None else (math.nan, math.nan)
        rows.append(
            {
                "room": f"synth {i}",
                "roll": roll,
                "pitch": pitch,
                "found": found,
                "error": max(abs(found[0] - roll), abs(found[1] - pitch)),
            }
        )
        print(f"tilted synth {i}: roll {roll:+.2f} pitch {pitch:+.2f} -> {found[0]:+.2f} {found[1]:+.2f}", flush=True)
    return rows


def twin_rows(count: int, workdir: Path) -> list[dict]:
    """--twins: mean IoU-B of the default pipeline on level rooms and their tilted twins."""
    from pipeline.commands.synth import scene_seed
    from pipeline.config import PipelineConfig
    from pipeline.geometry.boxes import OrientedBox, box_iou, oriented_box_of_mesh
    from pipeline.io import load_inputs
    from pipeline.runner import Pipeline
    from pipeline.synth.scene import generate_scene, write_scene

    rows = []
    for i in range(count):
        row = {"room": f"synth {i}"}
        for tag, tilt in (("level", (0.0, 0.0)), ("tilted", (8.0, -5.0))):
            folder = write_scene(
                generate_scene(scene_seed(600, i), size=512, roll=tilt[0], pitch=tilt[1]), workdir / f"{tag}_{i}"
            )
            gt = json.loads((folder / "gt.json").read_text())
            result = Pipeline(PipelineConfig()).run(
                load_inputs(str(folder)), workdir / f"work_{tag}_{i}", out_dir=workdir / f"out_{tag}_{i}"
            )
            placed = {o.name: o for o in result.placed}
            ious = []
            for inst in gt["instances"]:
                b, o = inst["box"], placed.get(inst["name"])
                truth = OrientedBox(np.array(b["centre"]), np.array(b["extents"]), b["yaw"])
                ious.append(box_iou(oriented_box_of_mesh(o.asset.mesh, o.T), truth) if o is not None else 0.0)
            row[tag] = float(np.mean(ious))
            row[f"{tag}_tilt"] = result.upright
        rows.append(row)
        print(f"twin {i}: IoU-B level {row['level']:.3f}, tilted {row['tilted']:.3f}", flush=True)
    return rows


def tilt_report(tilted: list[dict], twins: list[dict]) -> str:
    lines = []
    if tilted:
        worst = max(r["error"] for r in tilted)
        lines += [
            "",
            f"Tilt on {len(tilted)} synthetic rooms rendered with roll and pitch up to 15 degrees "
            f"(`--tilted {len(tilted)}`): largest error {worst:.2f} deg (target <= 1), "
            f"mean {np.mean([r['error'] for r in tilted]):.2f} deg.",
            "",
            "| room | true roll / pitch | found roll / pitch |",
            "|---|---|---|",
        ]
        lines += [
            f"| {r['room']} | {r['roll']:+.2f} / {r['pitch']:+.2f} | {r['found'][0]:+.2f} / {r['found'][1]:+.2f} |"
            for r in tilted
        ]
    if twins:
        lines += [
            "",
            f"Tilted twins (`--twins {len(twins)}`): the default pipeline on a level synthetic room and on "
            "the same room seen from a camera at roll 8, pitch -5 (levelled first), mean IoU-B against "
            "gt.json (target: within 0.03).",
            "",
            "| room | level | tilted | difference |",
            "|---|---|---|---|",
        ]
        lines += [
            f"| {r['room']} | {r['level']:.3f} | {r['tilted']:.3f} | {r['tilted'] - r['level']:+.3f} |" for r in twins
        ]
    return "\n".join(lines) + ("\n" if lines else "")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rooms", type=Path, default=SHARED / "real", help="folder of rooms with gt_real.json")
    p.add_argument(
        "--panoramas",
        type=Path,
        default=SHARED / "panoramas",
        help="folder with bathroom_mp3d.png and its .layout.json (skipped when absent)",
    )
    p.add_argument("--tilted", type=int, default=0, help="also N tilted synthetic rooms: the tilt found")
    p.add_argument("--twins", type=int, default=0, help="also K level / tilted synthetic twins through the pipeline")
    p.add_argument("--workdir", type=Path, default=Path("/tmp/layout_bench"), help="where --twins writes its runs")
    p.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = p.parse_args()
    if not args.rooms.is_dir():
        print(f"{args.rooms} is not a folder; pass --rooms DIR (folders with gt_real.json and panoramas/)")
        return 2
    rooms = list(real_rooms(args.rooms))
    bath = bathroom(args.panoramas)
    if bath is not None:
        rooms.append(bath)
    rows = []
    for name, rgb, truth in rooms:
        row = {"room": name, **{s: score(rgb, truth, s) for s in SETTINGS}}
        rows.append(row)
        g, i = row["given"], row["image"]
        print(
            f"{name}: 2D IoU {g['iou2d']:.3f} / {i['iou2d']:.3f}, 3D {g['iou3d']:.3f} / {i['iou3d']:.3f}, "
            f"cam {i['cam']:+.3f} m, ceil {g['ceil']:+.3f} / {i['ceil']:+.3f} m, {g['source']} / {i['source']}"
            f"{', ' + g['error'] if g['error'] else ''}",
            flush=True,
        )
    command = "python bench/layout_bench.py" + ("" if args.rooms == SHARED / "real" else f" --rooms {args.rooms}")
    command += "" if args.panoramas == SHARED / "panoramas" else f" --panoramas {args.panoramas}"
    command += f" --tilted {args.tilted}" if args.tilted else ""
    command += f" --twins {args.twins}" if args.twins else ""
    text = report(rows, command) + tilt_report(tilt_rows(args.tilted), twin_rows(args.twins, args.workdir))
    print(text)
    if not args.no_write:
        write_doc_section(REPO / "docs" / "benchmarks.md", SECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
