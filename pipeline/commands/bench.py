"""``pano3d bench``: the paper's Table 1 (and runtime table) for any pipeline configs on
seeded synthetic rooms (``pipeline.eval.benchmark``)."""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from pipeline.errors import Pano3DError
from pipeline.threads import DEFAULT_THREADS


def add_parser(sub) -> None:
    from pipeline.eval.benchmark import BUILTIN_METHODS, DEFAULT_METHODS, DEPTHS, GENERATORS

    p = sub.add_parser(
        "bench",
        help="score pipeline configs against synthetic ground truth (the paper's Table 1)",
        description="Run every method on every scene with ground-truth masks, score the placed objects "
        "(CD-S, CD-O, F-Score-S, F-Score-O, IoU-B; conventions section 8) and time every stage.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--scenes", help="folder of scene folders made by pano3d synth (each with gt.json)")
    src.add_argument("--synth-count", type=int, help="benchmark N seeded synthetic rooms (rendered once, reused)")
    p.add_argument("--synth-seed", type=int, default=0, help="seed of the synthetic set (default 0)")
    p.add_argument(
        "--synth-dir", help="where the synthetic rooms are kept (default: next to --out, synth-<count>-<seed>/)"
    )
    p.add_argument(
        "--methods",
        nargs="+",
        metavar="NAME[=CONFIG]",
        default=list(DEFAULT_METHODS),
        help=f"built-in: {', '.join(BUILTIN_METHODS)} (default: {' '.join(DEFAULT_METHODS)}); your own as "
        "NAME=file.yaml or NAME=key=value,key=value (pipeline --set overrides)",
    )
    p.add_argument(
        "--depth",
        choices=list(DEPTHS),
        default="gt",
        help="depth source: gt (the rooms' exact depth), floor-prior (none: priors from the masks), "
        "given (the scene's depth file through the input path)",
    )
    p.add_argument(
        "--generator",
        choices=list(GENERATORS),
        default="oracle",
        help="oracle: the true asset, stretched and turned; library: retrieval with the true asset "
        "in the library; library-loo: retrieval with it left out (shape discrepancy)",
    )
    p.add_argument("--config", help="YAML pipeline config every method starts from")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override for every method (repeatable)",
    )
    p.add_argument(
        "--views",
        type=int,
        default=1,
        help="panoramas per room (default 1); N > 1 scores fused scenes with poses given and estimated "
        "against each view alone (pipeline/multiview/bench.py; --synth-count renders the rooms with N views)",
    )
    p.add_argument("--synth-size", type=int, default=512, help="panorama height of --synth-count rooms (default 512)")
    p.add_argument("--limit", type=int, help="first N scenes only")
    p.add_argument("--jobs", type=int, default=1, help="scenes in parallel processes (default 1)")
    p.add_argument(
        "--threads",
        type=int,
        default=DEFAULT_THREADS,
        help=f"torch and OpenCV threads per process (default {DEFAULT_THREADS}: on a small machine more threads "
        "only contend)",
    )
    p.add_argument("--out", required=True, help="results JSON")
    p.add_argument("--markdown", help="also write the tables as Markdown here")
    p.add_argument("--plots", help="also write PNG plots to this folder (matplotlib)")
    p.add_argument(
        "--fresh",
        action="store_true",
        help="run every scene again, ignoring the results an earlier run with the same --out and settings saved",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def scene_folders(args: argparse.Namespace) -> list[Path]:
    if args.scenes:
        root = Path(args.scenes)
        if not root.is_dir():
            raise Pano3DError(f"--scenes {root} is not a folder")
        scenes = sorted(p for p in root.iterdir() if p.is_dir() and (p / "gt.json").is_file())
        if not scenes and (root / "gt.json").is_file():
            scenes = [root]
        if not scenes:
            raise Pano3DError(
                f"--scenes {root} holds no scene folders with gt.json; make some with "
                f"pano3d synth --count N --out {root}"
            )
        return scenes[: args.limit]
    # the default set's folder name is kept; other views or sizes say theirs
    shape = "" if (args.views, args.synth_size) == (1, 512) else f"-v{args.views}-{args.synth_size}"
    return synth_set(
        args.synth_count,
        args.synth_seed,
        Path(args.synth_dir)
        if args.synth_dir
        else Path(args.out).resolve().parent / f"synth-{args.synth_count}-{args.synth_seed}{shape}",
        args.jobs,
        quiet=args.quiet,
        views=args.views,
        size=args.synth_size,
    )[: args.limit]


def synth_set(
    count: int, seed: int, folder: Path, jobs: int, quiet: bool = False, views: int = 1, size: int = 512
) -> list[Path]:
    """The seeded set in `folder`, rendering only the scenes that are missing or were
    made from another seed, view count or size (scene i depends only on (seed, i))."""
    import json

    from pipeline.commands.synth import scene_seed, write_scene_set

    if count < 1:
        raise Pano3DError("--synth-count must be at least 1")
    wanted = [folder / f"scene_{i:04d}" for i in range(count)]

    def ok(i: int, path: Path) -> bool:
        try:
            gt = json.loads((path / "gt.json").read_text())
        except (OSError, ValueError):
            return False
        # a single-view room has no "views"; gt.json's size is [height, width]
        return (
            gt.get("seed") == scene_seed(seed, i)
            and len(gt.get("views") or {"": None}) == views
            and (gt.get("size") or [size])[0] == size
        )

    missing = [i for i, p in enumerate(wanted) if not ok(i, p)]
    if missing:
        if not quiet:
            print(f"rendering {len(missing)} synthetic rooms into {folder} ...", file=sys.stderr, flush=True)
        # the set is written whole (cheap next to the benchmark); scenes are reproducible
        write_scene_set(
            seed,
            count,
            folder,
            jobs=max(jobs, 1),
            size=size,
            views=views,
            log=(lambda line: None) if quiet else (lambda line: print(line, file=sys.stderr, flush=True)),
        )
    return wanted


class Progress:
    """One line per finished scene, with the elapsed time and an estimate of what is left."""

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet, self.stream, self.t0 = quiet, stream or sys.stderr, time.perf_counter()
        self.kept = 0

    def __call__(self, done: int, total: int, scene: dict, kept: bool = False) -> None:
        if self.quiet:
            return
        if kept:
            self.kept += 1
            self.stream.write(
                f"[{'#' * int(20 * done / total):<20}] {done}/{total} {scene['scene']}: "
                "kept from the earlier run (--fresh runs it again)\n"
            )
            self.stream.flush()
            return
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / max(done - self.kept, 1) * (total - done)
        bar = "#" * int(20 * done / total)
        parts = []
        for name, r in scene.get("methods", {}).items():
            parts.append(f"{name} {r['metrics']['iou_b']:.2f}" if r.get("metrics") else f"{name} FAILED")
        what = ", ".join(parts) if scene["status"] == "ok" else f"FAILED: {scene['error']}"
        self.stream.write(
            f"[{bar:<20}] {done}/{total} {elapsed:6.0f} s (about {eta:.0f} s left) {scene['scene']}: {what}\n"
        )
        self.stream.flush()


def run(args: argparse.Namespace) -> int:
    from pipeline.eval.benchmark import BenchSettings, markdown, parse_method, plots, run_bench, write_json

    if args.jobs < 1 or args.threads < 1 or args.views < 1:
        raise Pano3DError("--jobs, --threads and --views must be at least 1")
    methods = [parse_method(m) for m in args.methods]
    settings = BenchSettings(
        depth=args.depth,
        generator=args.generator,
        overrides=tuple(args.overrides),
        config_file=args.config,
        threads=args.threads,
    )
    for method in methods:
        settings.config(method)  # a bad override fails now, before any room is rendered or run
    scenes = scene_folders(args)
    if args.views > 1:
        return run_views(args, scenes, [m for m in methods if not m.is_pseudo], settings)
    # each finished scene is saved next to the results, so an interrupted run resumes
    parts = Path(str(args.out) + ".parts")
    if args.fresh and parts.is_dir():
        shutil.rmtree(parts)
    results = run_bench(scenes, methods, settings, jobs=args.jobs, progress=Progress(args.quiet), parts=parts)
    write_json(results, args.out)
    table = markdown(results)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(table)
    if args.plots:
        for path in plots(results, args.plots):
            print(f"wrote {path}", file=sys.stderr)
    print(table)
    print(f"results in {args.out}" + (f", tables in {args.markdown}" if args.markdown else ""))
    failed = results["meta"]["failed_scenes"]
    if failed == len(scenes):
        print("pano3d: error: every scene failed (see the results file)", file=sys.stderr)
        return 1
    return 0


def run_views(args: argparse.Namespace, scenes: list[Path], methods: list, settings) -> int:
    """`--views N`: fused rooms against each view alone (pipeline.multiview.bench), one
    process (the views of a room share checkpoints)."""
    from pipeline.eval.benchmark import write_json
    from pipeline.multiview.bench import run_views_scene, summarise_views, views_markdown
    from pipeline.threads import set_threads

    if not methods:
        raise Pano3DError("--views scores pipeline methods; pseudo-geometry has no fused counterpart")
    set_threads(args.threads)
    log = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    rows = [run_views_scene(scene, methods, settings, log) for scene in scenes]
    results = summarise_views(rows, settings, args.views)
    write_json(results, args.out)
    table = views_markdown(results)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(table)
    print(table)
    print(f"results in {args.out}")
    if results["meta"]["failed_scenes"] == len(scenes):
        print("pano3d: error: every scene failed (see the results file)", file=sys.stderr)
        return 1
    return 0
