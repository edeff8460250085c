"""Real-photo benchmark (issue 26): the product on real panoramas with box prompts.

    python bench/real_bench.py DIR [--out OUT] [--set KEY=VALUE ...] [--json OUT.json]
        [--markdown OUT.md] [--threads N]

Runs the default pipeline (or the --set overrides) on every panorama in DIR that has a
`<stem>.boxes.json` beside it (`<stem>.png` or `.jpg`), and scores every boxed object
with the four checks of `pipeline.physics.checks`: visible (re-rendered silhouette
IoU with its GrabCut mask >= 0.3), size within its label's range, supported (floor,
another object's top, or a wall for wall-mounted labels), inside the room (the
pipeline's own layout). Real panoramas have no 3D ground truth, so these are checks a
person would make, not accuracy. Per scene OUT/<stem>/ holds the pipeline's output
and `checks_topdown.png` (the floor plan, failed objects in red with their failed
checks); the novel view is the export's `preview/novel_view.png`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.config import load_config
from pipeline.io import load_inputs
from pipeline.physics.checks import ObjectCheck, scene_checks
from pipeline.runner import Pipeline

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
CHECKS = ("visible", "size", "supported", "inside")


def boxed_panoramas(folder: Path) -> list[tuple[Path, Path]]:
    """(panorama, boxes.json) pairs of a folder, sorted by name."""
    out = []
    for boxes in sorted(folder.glob("*.boxes.json")):
        stem = boxes.name[: -len(".boxes.json")]
        image = next((folder / f"{stem}{s}" for s in IMAGE_SUFFIXES if (folder / f"{stem}{s}").exists()), None)
        if image is not None:
            out.append((image, boxes))
    return out


def run_scene(image: Path, boxes: Path, out: Path, overrides: list[str]) -> tuple[list[ObjectCheck], dict]:
    """Run the pipeline on one panorama; its checks and a summary (layout, seconds)."""
    config = load_config(None, overrides)
    inputs = load_inputs(image, boxes=boxes, config=config.inputs)
    t0 = time.perf_counter()
    state, seconds = Pipeline(config).run_stages(inputs, out / "work", out_dir=out)
    result = state.result
    checks = scene_checks(result.objects, result.background.layout, result.camera_height)
    layout = result.background.layout
    write_topdown(result, checks, out / "checks_topdown.png")
    summary = {
        "seconds": round(time.perf_counter() - t0, 1),
        "camera_height": result.camera_height,
        "layout": None if layout is None else layout.source,
        "assets": {o.name: (o.asset.source if o.asset else None) for o in result.objects},
    }
    return checks, summary


def write_topdown(result, checks: list[ObjectCheck], path: Path) -> None:
    """The floor plan with each object named, its failed checks after its name, and
    failed objects drawn in red (passed ones in green)."""
    from PIL import Image

    from pipeline.export.previews import shown_objects
    from pipeline.geometry.boxes import oriented_box_of_mesh
    from pipeline.preview import topdown

    by_name = {c.name: c for c in checks}
    shown = shown_objects(result)
    boxes, labels, colors = [], [], []
    for _, o in shown:
        b = oriented_box_of_mesh(o.asset.mesh, o.T)
        boxes.append({"centre": np.asarray(b.centre), "extents": np.asarray(b.extents), "yaw": b.yaw})
        c = by_name[o.name]
        failed = [k for k in CHECKS if getattr(c, k) is not True]
        labels.append(o.name + ("" if not failed else " x " + ",".join(failed)))
        colors.append((30, 160, 60) if c.passed else (220, 30, 30))
    layout = result.background.layout
    if layout is not None and layout.polygon is not None:
        polygon = np.asarray(layout.polygon, dtype=np.float64)
    else:
        polygon = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(topdown(polygon, boxes, labels, size=640, colors=colors)).save(path)


def markdown(rows: list[dict], summaries: dict[str, dict]) -> str:
    lines = [
        "| scene | object | asset | visible (IoU) | size | supported | inside | all four |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def mark(v) -> str:
        return "-" if v is None else ("yes" if v else "**no**")

    for r in rows:
        iou = "" if r["mask_iou"] is None else f" ({r['mask_iou']:.2f})"
        support = f" ({r['support']})" if r["support"] else ""
        lines.append(
            f"| {r['scene']} | {r['name']} | {r['asset']} | {mark(r['visible'])}{iou} | {mark(r['size'])} "
            f"| {mark(r['supported'])}{support} | {mark(r['inside'])} | {mark(r['passed'])} |"
        )
    n = len(rows)
    shares = {k: sum(bool(r[k]) for r in rows) for k in (*CHECKS, "passed")}
    lines.append("")
    lines.append(
        f"Objects: {n}; "
        + ", ".join(f"{k} {v}/{n}" for k, v in shares.items() if k != "passed")
        + f"; **all four {shares['passed']}/{n} ({100 * shares['passed'] / max(n, 1):.0f} %)**."
    )
    lines.append("")
    lines.append(
        "Layouts: "
        + ", ".join(f"{s} {v['layout']}" for s, v in summaries.items())
        + "; seconds per scene: "
        + ", ".join(f"{s} {v['seconds']}" for s, v in summaries.items())
        + "."
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", help="folder of panoramas with <stem>.boxes.json beside them")
    ap.add_argument("--out", default="out/real_bench", help="output folder (one subfolder per scene)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="pipeline config override")
    ap.add_argument("--json", help="write the per-object results here")
    ap.add_argument("--markdown", help="write the table here")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    pairs = boxed_panoramas(Path(args.folder))
    if not pairs:
        print(f"real_bench: no <stem>.boxes.json with a panorama beside it in {args.folder}", file=sys.stderr)
        return 2
    rows, summaries = [], {}
    for image, boxes in pairs:
        scene = image.stem
        checks, summary = run_scene(image, boxes, Path(args.out) / scene, args.set)
        summaries[scene] = summary
        tj = json.loads((Path(args.out) / scene / "transforms.json").read_text())
        iou = {o["name"]: o.get("mask_iou") for o in tj["objects"]}
        for c in checks:
            rows.append(
                {
                    "scene": scene,
                    "name": c.name,
                    "label": c.label,
                    "asset": summary["assets"].get(c.name),
                    "mask_iou": iou.get(c.name),
                    "visible": c.visible,
                    "size": c.size,
                    "supported": c.supported,
                    "support": c.support,
                    "inside": c.inside,
                    "passed": c.passed,
                    "reasons": c.reasons,
                }
            )
        print(
            f"{scene}: {sum(c.passed for c in checks)}/{len(checks)} pass all four ({summary['seconds']} s)",
            file=sys.stderr,
        )
    text = markdown(rows, summaries)
    print(text)
    for r in rows:
        if r["reasons"]:
            print(f"  {r['scene']}/{r['name']}: " + "; ".join(r["reasons"]))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "scenes": summaries}, indent=1, default=str))
    if args.markdown:
        Path(args.markdown).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
