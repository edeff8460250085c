"""``pano3d compose``: a panorama (+ masks, boxes, depth) or a scene folder in, the
editable scene out."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from pipeline.errors import Pano3DError
from pipeline.progress import ProgressEvent
from pipeline.threads import DEFAULT_MAX_PROCESSES, DEFAULT_THREADS, MAX_THREADS, default_processes, set_threads


def add_parser(sub) -> None:
    p = sub.add_parser(
        "compose",
        help="reconstruct an editable 3D scene from a panorama or a scene folder",
        description="Reconstruct an editable 3D scene: one GLB node per object, Gaussian PLY, "
        "transforms.json and previews in OUT.",
    )
    p.add_argument("source", help="a scene folder (panoramas/, masks/, depth/) or a panorama image")
    p.add_argument("-o", "--out", required=True, help="output folder")
    m = p.add_mutually_exclusive_group()
    m.add_argument("--masks", help="folder of <instance>.png masks (label = name without a trailing _<n>)")
    m.add_argument("--label-map", help="instance label map PNG (8/16-bit, 0 = background)")
    m.add_argument("--coco", help="masks as COCO run-length-encoded JSON (SAM output, annotation tools)")
    m.add_argument("--boxes", help="box prompts JSON {instance: [x0, y0, x1, y1]} in panorama pixels")
    p.add_argument("--labels", help="labels JSON for --label-map")
    p.add_argument("--depth", help="ray-length depth: 16-bit PNG in mm, .npy or .exr in metres")
    p.add_argument(
        "--assets", help="folder of your own meshes, <instance>.glb|obj|ply (used with --set generate.backend=upload)"
    )
    p.add_argument("--config", help="YAML pipeline config")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set align.backend=icp (repeatable)",
    )
    p.add_argument("--workdir", help="checkpoint folder; rerun with the same one to resume (default: a temp dir)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument(
        "--threads",
        type=int,
        default=DEFAULT_THREADS,
        help=f"torch and OpenCV threads (default {DEFAULT_THREADS}: on a shared or small machine more threads "
        "spin against each other; see docs/benchmarks.md)",
    )
    p.add_argument(
        "--processes",
        type=int,
        help="processes for the align and refine stages' objects and the export's novel view (default: the "
        f"usable cores divided by --threads, at most {DEFAULT_MAX_PROCESSES}; 1: no fork); the results do not "
        "depend on it",
    )
    p.set_defaults(func=run)


class ProgressPrinter:
    """A one-line progress bar on a terminal; one line per stage event otherwise."""

    def __init__(self, stream=None, quiet: bool = False):
        # sys.stderr when called, not when this module was imported (a test's capture
        # may have replaced it then, and closed it since).
        self.stream = stream or sys.stderr
        self.quiet = quiet
        self.tty = self.stream.isatty()

    def __call__(self, e: ProgressEvent) -> None:
        if self.quiet:
            return
        if self.tty:
            width = 30
            done = int(round(e.fraction * width))
            unit = f" {e.index + 1}/{e.total}" if e.index is not None and e.total else ""
            bar = f"[{'#' * done}{'.' * (width - done)}] {e.fraction * 100:5.1f}%"
            line = f"\r{bar} {e.stage:<10} {e.status:<8}{unit} {e.message[:40]}"
            self.stream.write(line.ljust(100)[:100])
            if e.stage == "export" and e.status == "finished":
                self.stream.write("\n")
            self.stream.flush()
        elif e.status != "progress":
            self.stream.write(f"{e.elapsed:7.1f}s {e.fraction * 100:5.1f}% {e.stage:<10} {e.status:<8} {e.message}\n")
            self.stream.flush()


def run(args: argparse.Namespace) -> int:
    from pipeline.config import load_config
    from pipeline.io import load_inputs
    from pipeline.io.load import CLI_FLAGS
    from pipeline.multiview.views import is_multi_view
    from pipeline.runner import Pipeline

    if not 1 <= args.threads <= MAX_THREADS:
        raise Pano3DError(f"--threads must be 1 .. {MAX_THREADS}, got {args.threads}")
    if args.processes is not None and args.processes < 1:
        raise Pano3DError(f"--processes must be at least 1, got {args.processes}")
    set_threads(args.threads)
    processes = args.processes or default_processes(args.threads)
    config = load_config(args.config, args.overrides)
    if is_multi_view(args.source):
        return run_views(args, config)
    inputs = load_inputs(
        args.source,
        masks=args.masks,
        label_map=args.label_map,
        labels=args.labels,
        coco=args.coco,
        boxes=args.boxes,
        depth=args.depth,
        config=config.inputs,
        detect=config.segment.detects,
        names=CLI_FLAGS,
    )
    if args.assets:
        from pipeline.generators.upload import match_uploads

        matched, unmatched = match_uploads(args.assets, [i.name for i in inputs.instances])
        inputs.assets.update(matched)
        inputs.warnings += [f"--assets: {f} matches no instance name" for f in unmatched]
    for w in inputs.warnings:
        print(f"warning: {w}", file=sys.stderr)
    out = Path(args.out)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pano3d-") as tmp:
        workdir = Path(args.workdir) if args.workdir else Path(tmp)
        result = Pipeline(config, processes).run(inputs, workdir, ProgressPrinter(quiet=args.quiet), out_dir=out)
    print(summary_table(result, time.perf_counter() - t0, inputs.warnings))
    if not result.placed:
        print("pano3d: error: no object could be placed (see the table above)", file=sys.stderr)
        return 1
    return 0


def run_views(args: argparse.Namespace, config) -> int:
    """`pano3d compose FOLDER` for a folder of several panoramas: one fused scene
    (`pipeline.multiview.compose`); masks, boxes and depth come from the folder, per view."""
    from pipeline.multiview.compose import compose_views
    from pipeline.multiview.views import scan_views

    flags = [
        f
        for f, v in (
            ("--masks", args.masks),
            ("--label-map", args.label_map),
            ("--coco", args.coco),
            ("--boxes", args.boxes),
            ("--labels", args.labels),
            ("--depth", args.depth),
        )
        if v
    ]
    if flags:
        raise Pano3DError(
            f"{args.source} holds several panoramas: {', '.join(flags)} name one panorama's inputs; put each "
            "view's masks in masks/<view>/ (or box prompts in boxes.json keyed by view) and its depth in "
            "depth/<view>.npy"
        )
    folder = scan_views(args.source)
    assets: dict[str, str] = {}
    if args.assets:
        from pipeline.generators.upload import match_uploads

        names = sorted({p.stem for v in folder.views if v.masks is not None for p in v.masks.glob("*.png")})
        assets, unmatched = match_uploads(args.assets, names)
        for f in unmatched:
            print(f"warning: --assets: {f} matches no instance name", file=sys.stderr)
    out = Path(args.out)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pano3d-") as tmp:
        workdir = Path(args.workdir) if args.workdir else Path(tmp)
        result, _ = compose_views(folder, config, workdir, out, ProgressPrinter(quiet=args.quiet), assets=assets)
    print(summary_table(result, time.perf_counter() - t0))
    if not result.placed:
        print("pano3d: error: no object could be placed (see the table above)", file=sys.stderr)
        return 1
    return 0


def summary_table(result, total_seconds: float, printed: Sequence[str] = ()) -> str:
    """The per-object table, every object's warnings and the scene's (less those already
    `printed`), the stage times and the totals."""
    lines = [f"{'object':<24} {'label':<16} {'status':<8} {'seconds':>8}  note"]
    for o in result.objects:
        note = o.error or (o.asset.source if o.asset else "")
        lines.append(f"{o.name:<24} {o.label:<16} {o.status:<8} {sum(o.seconds.values()):8.2f}  {note}")
    for o in result.objects:
        lines += [f"warning: {o.name}: {w}" for w in o.warnings]
    lines += [f"warning: {w}" for w in result.warnings if w not in printed]
    lines.append("")
    lines.append("  ".join(f"{s} {t:.2f}s" for s, t in result.seconds.items()))
    lines.append(
        f"placed {len(result.placed)} / {len(result.objects)} objects in {total_seconds:.1f} s; "
        f"files in {result.outputs.get('transforms.json', '?').rsplit('/', 1)[0]}"
    )
    return "\n".join(lines)
