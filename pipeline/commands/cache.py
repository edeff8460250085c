"""``pano3d cache``: render an asset library's template cache now (`make install` and
the Docker images run it), so that no job pays for it: a cold cache made the first
library job of a machine take 50-150 s longer."""

from __future__ import annotations

import argparse
import time


def add_parser(sub) -> None:
    p = sub.add_parser(
        "cache",
        help="render the asset library's template cache now, not in the first job",
        description="Render (or check) the retrieval templates of every asset of the library into the template "
        "cache ($PANO3D_CACHE, default ~/.cache/pano3d), so no job pays for them.",
    )
    p.add_argument("--library", help="asset folder with catalogue.json (default: the shipped library)")
    p.add_argument("--cache-dir", help="template cache folder (default: $PANO3D_CACHE or ~/.cache/pano3d)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pipeline.generators.cache import cache_root
    from pipeline.stages.generate import library_generator

    t0 = time.perf_counter()
    generator = library_generator(args.library, args.cache_dir, candidates=1).prepare()
    count = len(generator.library.ids())
    print(f"templates of {count} assets in {cache_root(args.cache_dir)} ({time.perf_counter() - t0:.1f} s)")
    return 0
