"""``pano3d synth``: synthetic ground-truth rooms, one, a seeded set, or from a prompt."""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from pipeline.errors import Pano3DError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "synth",
        help="render synthetic furnished rooms with exact ground truth (scene folders)",
        description="Render seeded synthetic rooms as scene folders (panorama, masks, depth, gt.json). "
        "The same seed and options give byte-identical files.",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--room",
        default=None,
        help="room type: bedroom, living room, office, dining room, kitchen, bathroom (default: drawn from the seed)",
    )
    p.add_argument("--objects", type=int, default=8, help="objects to try to place (default 8)")
    p.add_argument("--size", type=int, default=512, help="panorama height in pixels, width is twice (default 512)")
    p.add_argument("--count", type=int, default=None, help="write N scenes to OUT/scene_0000 ... instead of one")
    p.add_argument(
        "--prompt",
        default=None,
        help='English description of the room, e.g. "a bedroom with a double bed and two nightstands"',
    )
    p.add_argument("--jobs", type=int, default=None, help="parallel processes for --count (default: CPU count)")
    p.add_argument(
        "--roll",
        type=float,
        default=0.0,
        help="camera roll, degrees (default 0: level; the room and "
        "gt.json stay level, the panorama is the tilted camera's)",
    )
    p.add_argument("--pitch", type=float, default=0.0, help="camera pitch, degrees (default 0)")
    p.add_argument(
        "--views",
        type=int,
        default=1,
        help="panoramas of the same room from N level cameras (default 1: panoramas/pano.png as ever); "
        "several write panoramas/view_<k>.png, masks/view_<k>/, depth per view and poses.json",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def scene_seed(seed: int, index: int) -> int:
    """Seed of scene `index` of a set: independent streams, reproducible from (seed, index)."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _one(args: tuple) -> tuple[str, int, float]:
    seed, room, objects, size, out, tilt, views = args
    from pipeline.synth.scene import generate_scene
    from pipeline.synth.views import render_views, write_views

    t = time.perf_counter()
    scene = generate_scene(seed, room_type=room, n_objects=objects, size=size, roll=tilt[0], pitch=tilt[1])
    write_views(scene, render_views(scene, views), out)
    return str(out), len(scene.objects), time.perf_counter() - t


def run(args: argparse.Namespace) -> int:
    room = args.room.replace("_", " ").replace("-", " ") if args.room else None
    if args.objects < 1:
        raise Pano3DError("--objects must be at least 1")
    if abs(args.roll) > 45 or abs(args.pitch) > 45:
        raise Pano3DError("--roll and --pitch must be within 45 degrees (a camera tilted more is not a room capture)")
    tilt = (args.roll, args.pitch)
    if args.views != 1 and any(tilt):
        raise Pano3DError("--views renders level cameras; drop --roll/--pitch")
    out = Path(args.out)
    if args.prompt is not None:
        if args.count:
            raise Pano3DError("--prompt makes one scene; drop --count")
        return _from_prompt(args.prompt, args.seed, args.size, out, args.views)
    if args.count is None:
        path, n, secs = _one((args.seed, room, args.objects, args.size, out, tilt, args.views))
        print(f"wrote {path} ({n} objects, {secs:.1f} s)")
        return 0
    if args.count < 1:
        raise Pano3DError("--count must be at least 1")
    t0 = time.perf_counter()
    write_scene_set(
        args.seed,
        args.count,
        out,
        jobs=args.jobs,
        room=room,
        objects=args.objects,
        size=args.size,
        tilt=tilt,
        views=args.views,
    )
    print(f"wrote {args.count} scenes to {out} in {time.perf_counter() - t0:.1f} s")
    return 0


def write_scene_set(
    seed: int,
    count: int,
    out: Path,
    *,
    jobs: int | None = None,
    room: str | None = None,
    objects: int = 8,
    size: int = 512,
    log=None,
    tilt: tuple[float, float] = (0.0, 0.0),
    views: int = 1,
) -> list[Path]:
    """Write `count` seeded scenes to out/scene_0000 ... in parallel processes; returns
    their folders. Scene i depends only on (seed, i): a set of 50 starts with the 20 of
    a set of 20 with the same seed. tilt: the camera's (roll, pitch) degrees, every scene;
    views: panoramas per scene (`pipeline.synth.views`)."""
    jobs = max(1, min(jobs or os.cpu_count() or 1, count))
    tasks = [
        (scene_seed(seed, i), room, objects, size, Path(out) / f"scene_{i:04d}", tilt, views) for i in range(count)
    ]
    log = log or (lambda line: print(line, flush=True))
    with ProcessPoolExecutor(max_workers=jobs) if jobs > 1 else _Inline() as pool:
        for k, (path, n, secs) in enumerate(pool.map(_one, tasks), start=1):
            log(f"[{k}/{count}] {path}: {n} objects, {secs:.1f} s")
    return [t[4] for t in tasks]


class _Inline:
    """A one-process stand-in for ProcessPoolExecutor (no fork for a single job)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def map(self, fn, items):
        return map(fn, items)


def _from_prompt(prompt: str, seed: int, size: int, out: Path, views: int = 1) -> int:
    from pipeline.synth.scene import scene_from_prompt
    from pipeline.synth.views import render_views, write_views

    scene, parsed = scene_from_prompt(prompt, seed, size)
    write_views(scene, render_views(scene, views), out, extra={"prompt": prompt, "parsed": parsed})
    placed = [p.label for p in scene.objects]
    print(f"room: {parsed['room_type']}; placed {len(placed)} of {len(parsed['labels'])}: {', '.join(placed)}")
    if parsed["unknown_words"]:
        print(f"words not used: {', '.join(parsed['unknown_words'])}", file=sys.stderr)
    missing = parsed["not_placed"]
    if missing:
        print(f"could not fit: {', '.join(missing)}", file=sys.stderr)
    print(f"wrote {out}")
    return 0
