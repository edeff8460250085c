"""Real pair benchmark (issue 24): two panoramas of one real room, composed as one scene.

    python bench/real_pair_bench.py [--panoramas DIR] [--out OUT] [--json OUT.json] [--no-write]

The pair is the Stanford 2D-3D-S office of ../shared/panoramas, photographed from two
spots (`office_stanford2d3d_a.png`, `_b.png`). View a's box prompts are the folder's
`office_stanford2d3d_a.boxes.json`; view b's, for the same four instances, are drawn
by eye for this bench (VIEW_B_BOXES). No poses, no depth, no masks: what a user with
two photos has. The images are read from ../shared and never copied into the project.

Real photos have no 3D ground truth, so the bench measures what a person would check:
the registration (yaw, baseline, inliers, confidence) and, per view, every object's
re-rendered silhouette IoU with its GrabCut mask in that view, for

- the fused scene (`pano3d compose` on the two-view folder), seen from each view's
  registered camera;
- each single-view scene, seen from its own camera and from the other view's camera
  (moved by the fused run's registered pose: a single view's objects are fitted to one
  photo, so the other photo shows how far off they are).

Results replace the "## Real pair (issue 24)" section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.config import PipelineConfig
from pipeline.eval.benchmark import write_doc_section
from pipeline.export.previews import SceneCaster, mask_iou

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SECTION = "## Real pair (issue 24)"
STEMS = {"a": "office_stanford2d3d_a", "b": "office_stanford2d3d_b"}
#: View b's box prompts (x0, y0, x1, y1 in pixels of the 1024 x 512 panorama), drawn by
#: eye around the same instances as view a's boxes.json.
VIEW_B_BOXES = {
    "filing_cabinet_1": [205, 228, 252, 358],
    "office_chair_1": [372, 285, 430, 375],
    "office_chair_2": [405, 300, 480, 400],
    "bookcase_1": [783, 257, 838, 365],
}


def make_pair(panoramas: Path, folder: Path) -> dict[str, dict]:
    """Write the two-view scene folder (panoramas/a.png, b.png, boxes.json keyed by
    view) and return its boxes."""
    (folder / "panoramas").mkdir(parents=True, exist_ok=True)
    for view, stem in STEMS.items():
        shutil.copyfile(panoramas / f"{stem}.png", folder / "panoramas" / f"{view}.png")
    boxes = {"a": json.loads((panoramas / f"{STEMS['a']}.boxes.json").read_text()), "b": VIEW_B_BOXES}
    (folder / "boxes.json").write_text(json.dumps(boxes))
    return boxes


def silhouette_ious(objects, masks: dict[str, np.ndarray], pose_inv: np.ndarray, camera_height: float) -> dict:
    """{name: IoU} of each placed object's visible silhouette from a camera whose
    world-to-camera transform is pose_inv (4 x 4) with its view's (H, W) bool masks."""
    from pipeline.multiview.compose import seen_from

    seen = seen_from(objects, pose_inv, camera_height)
    height = next(iter(masks.values())).shape[0]
    instances = SceneCaster.of(seen).instance_map(height)
    out = {}
    for k, o in enumerate(seen.objects):
        if o.status == "placed" and o.name in masks:
            out[o.name] = mask_iou(masks[o.name], instances == k)
    return out


def run(panoramas: Path, out: Path) -> dict:
    from pipeline.io import load_inputs
    from pipeline.multiview.compose import _mask_of, compose_views
    from pipeline.runner import Pipeline

    config = PipelineConfig()
    folder = out / "pair"
    boxes = make_pair(panoramas, folder)
    t0 = time.perf_counter()
    result, runs = compose_views(folder, config, out / "work", out / "fused")
    fused_seconds = time.perf_counter() - t0
    views = [r.view.name for r in runs]
    poses = {r.view.name: r.pose for r in runs}
    masks = {
        r.view.name: {n: np.asarray(m, bool) for n in boxes[r.view.name] if (m := _mask_of(r.state, n)) is not None}
        for r in runs
    }
    row: dict = {"views": views, "fused_seconds": round(fused_seconds, 1)}
    entry = json.loads((out / "fused" / "transforms.json").read_text())["views"]
    row["registration"] = next((v.get("registration") for v in entry["views"] if v.get("registration")), None)
    row["scale"] = entry["scale"]
    row["baseline_m"] = round(float(np.linalg.norm(np.asarray(entry["views"][1]["c2w"])[:3, 3])), 4)
    row["fused"] = {
        v: silhouette_ious(result.objects, masks[v], np.linalg.inv(poses[v]), result.camera_height) for v in views
    }
    row["single"] = {}
    for v in views:
        inputs = load_inputs(
            folder / "panoramas" / f"{v}.png",
            boxes=_boxes_file(boxes[v], out / f"{v}.boxes.json"),
            config=config.inputs,
        )
        t = time.perf_counter()
        state, _ = Pipeline(config).run_stages(inputs, out / f"single-{v}" / "work", out_dir=out / f"single-{v}")
        objects = state.result.objects
        # The single view's scene in the reference frame, then seen from every view.
        to_ref = poses[v]
        row["single"][v] = {
            "seconds": round(time.perf_counter() - t, 1),
            "camera_height": float(state.result.camera_height),
            "seen_from": {
                w: silhouette_ious(
                    objects, masks[w], np.linalg.inv(poses[w]) @ to_ref, float(state.result.camera_height)
                )
                for w in views
            },
        }
    return row


def _boxes_file(boxes: dict, path: Path) -> Path:
    path.write_text(json.dumps(boxes))
    return path


def _scale_words(row: dict) -> str:
    scale = row.get("scale") or {}
    if "factor" not in scale:
        return str(scale.get("source", "-"))
    return (
        f"{scale['source']}, factor {scale['factor']:.3f} from {scale['objects']} objects, "
        f"final baseline {row['baseline_m']:.2f} m"
    )


def _mean(d: dict) -> float:
    return float(np.mean(list(d.values()))) if d else float("nan")


def report(row: dict, command: str) -> str:
    reg = row["registration"] or {}
    views = row["views"]
    lines = [
        SECTION,
        "",
        f"`{command}` on {platform.machine()} ({os.cpu_count()} CPUs shared with other jobs, load average "
        f"{os.getloadavg()[0]:.1f} at the end; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}), "
        f"{time.strftime('%Y-%m-%d')}, the default pipeline. The Stanford 2D-3D-S office of ../shared/panoramas "
        "from two spots, box prompts only (view b's drawn for this bench), no poses, no depth. No 3D ground truth: "
        "per view, each object's re-rendered silhouette IoU with its GrabCut mask in that view.",
        "",
        f"Registration: yaw {reg.get('yaw_deg', float('nan')):.1f} deg, "
        f"baseline {reg.get('baseline_m', float('nan')):.2f} m "
        f"(scale: {reg.get('scale_source', '-')}), {reg.get('inliers', 0)} inliers of {reg.get('matches', 0)} matches, "
        f"confidence {reg.get('confidence', float('nan')):.2f}. Scale: {_scale_words(row)}. "
        f"Fused run {row['fused_seconds']:.0f} s.",
        "",
        "| scene | " + " | ".join(f"IoU seen from {v} (mean)" for v in views) + " |",
        "|---|" + "---|" * len(views),
        "| fused | " + " | ".join(f"{_mean(row['fused'][v]):.3f}" for v in views) + " |",
    ]
    for v in views:
        seen = row["single"][v]["seen_from"]
        lines.append(f"| single view {v} | " + " | ".join(f"{_mean(seen[w]):.3f}" for w in views) + " |")
    lines += ["", "Per object (fused / single view a / single view b), seen from each view:", ""]
    lines += ["| object | " + " | ".join(f"from {v}" for v in views) + " |", "|---|" + "---|" * len(views)]
    for name in row["fused"][views[0]]:
        cells = []
        for w in views:
            parts = [row["fused"][w].get(name)] + [row["single"][v]["seen_from"][w].get(name) for v in views]
            cells.append(" / ".join("-" if p is None else f"{p:.2f}" for p in parts))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--panoramas", type=Path, default=SHARED / "panoramas", help="folder of the pair's panoramas")
    p.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temp dir)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    p.add_argument("--no-write", action="store_true", help="print the section, leave docs/benchmarks.md alone")
    args = p.parse_args(argv)
    if not all((args.panoramas / f"{s}.png").is_file() for s in STEMS.values()):
        print(f"real_pair_bench: the office pair is not in {args.panoramas} (see ../shared/README.md)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="pano3d-pair-") as tmp:
        out = args.out or Path(tmp)
        row = run(args.panoramas, out)
    command = "python bench/real_pair_bench.py" + (
        f" --panoramas {args.panoramas}" if args.panoramas != SHARED / "panoramas" else ""
    )
    text = report(row, command)
    print(text)
    if args.json:
        args.json.write_text(json.dumps(row, indent=1))
    if not args.no_write:
        write_doc_section(REPO / "docs" / "benchmarks.md", SECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
