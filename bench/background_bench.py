"""Background benchmark (issue 8): room layout, background depth, inpainting and time
on seeded synthetic rooms, and the layout of a real panorama.

    python bench/background_bench.py [--count 20] [--seed 300] [--scenes DIR] [--no-write]

Rooms are `pano3d synth --count N --seed S` (generated in-process, 512 x 1024, with
the furniture-free render `pipeline.synth.scene.render_empty_room` as ground truth),
or read from DIR when it holds such folders with empty/ (`write_scene(...,
empty_room=True)`). Per room:

- floor-polygon 2D IoU against gt.json, camera height and ceiling height errors, for
  the layout estimated from the image with the scale from the input depth (the
  synthetic folders carry one) and from the image alone (scale from priors);
- background depth: median relative error of the layout's ray length against the
  empty room's depth, over all pixels;
- inpainting PSNR against the empty room on the objects' pixels (both inpainters);
- seconds for inpainting + layout + background Gaussians (the `classical` stage's
  work without the room mesh), median of 3 runs.

The real bathroom (../shared/panoramas/bathroom_mp3d.png with its PanoAnnotator
layout, converted to the world frame as ../shared/README.md says) is scored by its
floor-polygon IoU with the annotation's camera height (1.6 m) as the scale. Results
replace the "## Background (issue 8)" section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image
from shapely.geometry import Polygon

from pipeline.background.inpaint import inpaint
from pipeline.background.layout import estimate_layout, occlusion_mask
from pipeline.background.splats import background_gaussians
from pipeline.background.surfaces import layout_depth
from pipeline.commands.synth import scene_seed
from pipeline.errors import Pano3DError
from pipeline.eval.benchmark import write_doc_section
from pipeline.synth.scene import generate_scene, render_empty_room

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "panoramas"
SECTION = "## Background (issue 8)"


def iou(a: np.ndarray, b: np.ndarray) -> float:
    pa, pb = Polygon(a), Polygon(b)
    return float(pa.intersection(pb).area / pa.union(pb).area)


def psnr(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> float:
    d = (a.astype(np.float64) - b.astype(np.float64))[where]
    return float(10 * math.log10(255.0**2 / max(float((d**2).mean()), 1e-12)))


def rooms(count: int, seed: int, folder: Path | None):
    """Yield (name, rgb, masks, depth, gt, empty rgb, empty depth) per room."""
    for i in range(count):
        if folder is not None:
            d = folder / f"scene_{i:04d}"
            gt = json.loads((d / "gt.json").read_text())
            rgb = np.asarray(Image.open(d / "panoramas" / "pano.png").convert("RGB"))
            masks = [np.asarray(Image.open(d / m["mask"])) > 127 for m in gt["instances"]]
            yield (
                d.name,
                rgb,
                masks,
                np.load(d / "depth" / "pano.npy"),
                gt,
                np.asarray(Image.open(d / "empty" / "pano.png").convert("RGB")),
                np.load(d / "empty" / "depth.npy"),
            )
            continue
        scene = generate_scene(scene_seed(seed, i), size=512)
        empty_rgb, empty_depth = render_empty_room(scene)
        gt = {
            "camera_height": scene.room.camera_height,
            "room": {"polygon": scene.room.polygon.tolist(), "height": scene.room.height},
        }
        masks = [scene.instance == k for k in range(len(scene.objects))]
        yield f"scene_{i:04d}", scene.rgb, masks, scene.depth, gt, empty_rgb, empty_depth


def stage_seconds(rgb: np.ndarray, masks: list[np.ndarray], depth: np.ndarray) -> float:
    """Inpainting + layout + background Gaussians as the classical stage runs them."""
    t = time.perf_counter()
    layout = estimate_layout(rgb, masks, None, depth=depth)
    _, surfaces = layout_depth(layout, rgb.shape[0])
    filled = inpaint(rgb, occlusion_mask(masks, rgb.shape[:2]), surfaces)
    background_gaussians(filled, layout, height=rgb.shape[0])
    return time.perf_counter() - t


def score_room(name, rgb, masks, depth, gt, empty_rgb, empty_depth) -> dict:
    polygon = np.asarray(gt["room"]["polygon"], dtype=np.float64)
    row: dict = {"room": name, "objects": len(masks)}
    for tag, kwargs in (("depth", {"depth": depth}), ("image", {})):
        try:
            lay = estimate_layout(rgb, masks, None, **kwargs)
        except Pano3DError as exc:
            row[f"{tag}_error"] = str(exc)
            row.update({f"{tag}_iou": 0.0, f"{tag}_cam": math.nan, f"{tag}_ceil": math.nan})
            continue
        row[f"{tag}_iou"] = iou(lay.polygon, polygon)
        row[f"{tag}_cam"] = lay.camera_height - gt["camera_height"]
        row[f"{tag}_ceil"] = lay.ceiling_height - gt["room"]["height"]
        if tag == "depth":
            ray, surfaces = layout_depth(lay, rgb.shape[0])
            ok = np.isfinite(empty_depth) & (empty_depth > 0)
            row["depth_rel"] = float(np.median(np.abs(ray[ok] - empty_depth[ok]) / empty_depth[ok]))
            objects = np.zeros(rgb.shape[:2], bool)
            for m in masks:
                objects |= m
            hole = occlusion_mask(masks, rgb.shape[:2])
            for backend in ("structured", "opencv"):
                row[f"psnr_{backend}"] = psnr(inpaint(rgb, hole, surfaces, backend=backend), empty_rgb, objects)
    row["seconds"] = statistics.median(stage_seconds(rgb, masks, depth) for _ in range(3))
    return row


def bathroom() -> dict | None:
    image, annotation = SHARED / "bathroom_mp3d.png", SHARED / "bathroom_mp3d.layout.json"
    if not image.is_file() or not annotation.is_file():
        return None
    ann = json.loads(annotation.read_text())
    truth = np.array([[p["xyz"][0], -p["xyz"][2]] for p in ann["layoutPoints"]["points"]])
    rgb = np.asarray(Image.open(image).convert("RGB"))
    t = time.perf_counter()
    lay = estimate_layout(rgb, [], float(ann["cameraHeight"]))
    return {
        "iou": iou(lay.polygon, truth),
        "ceil": lay.ceiling_height - float(ann["layoutHeight"]),
        "corners": len(lay.polygon),
        "truth_corners": len(truth),
        "seconds": time.perf_counter() - t,
    }


def _mean(rows: list[dict], key: str, absolute: bool = False) -> float:
    vals = [abs(r[key]) if absolute else r[key] for r in rows if key in r and np.isfinite(r[key])]
    return float(np.mean(vals)) if vals else math.nan


def report(rows: list[dict], bath: dict | None, args) -> str:
    def within(key: str, tol: float) -> str:
        vals = [r[key] for r in rows]
        return f"{sum(abs(v) <= tol for v in vals if np.isfinite(v))}/{len(vals)}"

    lines = [
        SECTION,
        "",
        f"`python bench/background_bench.py --count {args.count} --seed {args.seed}` on {platform.machine()} "
        f"({os.cpu_count()} CPUs shared with other jobs, load average {os.getloadavg()[0]:.1f} at the end; "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset: one thread per core')}), "
        f"{time.strftime('%Y-%m-%d')}. Rooms: `pano3d synth --count {args.count} --seed {args.seed}` "
        "(512 x 1024), ground truth from gt.json and the furniture-free render of each room.",
        "",
        "| metric | target | result |",
        "|---|---|---|",
        f"| floor-polygon IoU, mean (scale from the input depth) | >= 0.85 | {_mean(rows, 'depth_iou'):.3f} |",
        f"| floor-polygon IoU, mean (image only, scale from priors) | - | {_mean(rows, 'image_iou'):.3f} |",
        f"| camera height error, mean abs (from depth) | <= 0.10 m | {_mean(rows, 'depth_cam', True):.3f} m "
        f"({within('depth_cam', 0.10)} within 10 cm) |",
        f"| camera height error, mean abs (image only, priors) | - | {_mean(rows, 'image_cam', True):.3f} m "
        f"({within('image_cam', 0.10)} within 10 cm) |",
        f"| ceiling height error, mean abs (from depth) | <= 0.15 m | {_mean(rows, 'depth_ceil', True):.3f} m "
        f"({within('depth_ceil', 0.15)} within 15 cm) |",
        f"| background depth vs empty room, median relative error (mean over rooms) | <= 5 % | "
        f"{100 * _mean(rows, 'depth_rel'):.2f} % |",
        f"| inpainting PSNR on object pixels, structured (default) | report | "
        f"{_mean(rows, 'psnr_structured'):.2f} dB |",
        f"| inpainting PSNR on object pixels, opencv (Telea) | report | {_mean(rows, 'psnr_opencv'):.2f} dB |",
        f"| inpaint + layout + Gaussians, 512 x 1024, median over rooms | <= 4 s | "
        f"{statistics.median(r['seconds'] for r in rows):.2f} s (max {max(r['seconds'] for r in rows):.2f} s) |",
    ]
    if bath is not None:
        lines.append(
            f"| real bathroom (bathroom_mp3d), floor-polygon IoU | >= 0.75 | {bath['iou']:.3f} "
            f"({bath['corners']} corners fitted, {bath['truth_corners']} annotated) |"
        )
    else:
        lines.append("| real bathroom (bathroom_mp3d), floor-polygon IoU | >= 0.75 | not run (../shared missing) |")
    weak = [f"{r['room']} ({r['depth_iou']:.2f})" for r in rows if r["depth_iou"] < 0.85]
    lines += [
        "",
        "Notes:",
        "",
        "- Scale. The synthetic folders carry their rendered ray-length depth, so the camera height measured "
        "from the floor's depth is exact to the millimetre and the polygon IoU (depth) is the shape alone; "
        "the image-only rows are what a panorama without depth or a known camera height gets (scale from "
        "priors: camera 1.6 +- 0.15 m, ceiling 2.7 +- 0.3 m, combined with the measured ceiling/camera "
        "ratio).",
        f"- Rooms below IoU 0.85: {', '.join(weak) if weak else 'none'}. The known failure: a window on a far "
        "wall whose floor boundary is hidden by furniture passes for a farther wall seen through a gap.",
        "- Depth error is over all pixels of the empty room (walls, floor, ceiling); a wrong wall over a few "
        "degrees barely moves the median.",
        "- Inpainting PSNR is on the objects' own pixels only (the rest of the panorama is unchanged). Both "
        "fills are smooth: they keep a surface's colour and shading, not its texture (planks, tiles).",
        "- The bathroom has no object masks (real panoramas come without them): the sink cabinet, bathtub and "
        "mirror stand in front of its walls, the mirror shows a second room (it becomes an alcove in the "
        "fit). Scale: the annotation's camera height (1.6 m).",
        "- Times are wall-clock seconds per room under the load and thread setting above, not the product's "
        "speed on an idle machine.",
    ]
    lines += [
        "",
        "Per room:",
        "",
        "| room | objects | IoU (depth) | IoU (image) | camera h err (depth / image) m | "
        "ceiling err m | depth rel err | PSNR structured / opencv dB | s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['room']} | {r['objects']} | {r['depth_iou']:.3f} | {r['image_iou']:.3f} | "
            f"{r['depth_cam']:+.3f} / {r['image_cam']:+.3f} | {r['depth_ceil']:+.3f} | "
            f"{100 * r.get('depth_rel', math.nan):.2f} % | {r.get('psnr_structured', math.nan):.2f} / "
            f"{r.get('psnr_opencv', math.nan):.2f} | {r['seconds']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, default=20)
    p.add_argument("--seed", type=int, default=300)
    p.add_argument("--scenes", type=Path, default=None, help="folder of scene_NNNN/ with empty/ (else generate)")
    p.add_argument("--no-write", action="store_true", help="print only, leave docs/benchmarks.md alone")
    args = p.parse_args()
    rows = []
    for room in rooms(args.count, args.seed, args.scenes):
        rows.append(score_room(*room))
        r = rows[-1]
        print(
            f"{r['room']}: IoU {r['depth_iou']:.3f} / {r['image_iou']:.3f}, cam {r['depth_cam']:+.3f} / "
            f"{r['image_cam']:+.3f} m, ceil {r['depth_ceil']:+.3f} m, "
            f"depth {100 * r.get('depth_rel', math.nan):.2f} %, PSNR {r.get('psnr_structured', math.nan):.2f} dB, "
            f"{r['seconds']:.2f} s",
            flush=True,
        )
    bath = bathroom()
    if bath is not None:
        print(f"bathroom: IoU {bath['iou']:.3f}, ceiling {bath['ceil']:+.3f} m", flush=True)
    text = report(rows, bath, args)
    print(text)
    if not args.no_write:
        write_doc_section(REPO / "docs" / "benchmarks.md", SECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
