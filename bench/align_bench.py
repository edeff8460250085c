"""Alignment benchmark (issue 7): aligners x C2F x depth source on synthetic rooms.

    python bench/align_bench.py --scenes DIR [--aligners icp opt render-compare]
        [--depth gt floor-prior] [--limit N] [--json OUT.json] [--write-docs]

DIR holds `pano3d synth --count 20 --seed 100` scene folders (made there when
missing). Masks are the ground-truth masks, the generator is `oracle` (the ground-
truth asset with a seeded quarter turn and a per-axis stretch of 0.8-1.25), the
camera height is the scene's. For each depth source the stages up to `generate` run
once per scene; every aligner then places copies of the same assets, with the refine
stage off ("-") and on ("C2F", backend render-compare-step), physics on. Metrics are
conventions section 8 (pipeline.eval.metrics): CD-O, CD-S (m^2), F-Score-O, F-Score-S
(tau = 0.1 m), IoU-B, means over scenes, and the seconds per object of align
(+ refine): wall (the stages' own per-object times) and CPU (this process; on a shared
machine wall time also counts waiting for a core). --write-docs puts the table into
the "## Alignment (issue 7)" section of docs/benchmarks.md (between its table markers).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pipeline import registry
from pipeline.config import PipelineConfig, load_config
from pipeline.eval.benchmark import ground_truth, scene_metrics_of
from pipeline.eval.metrics import mean_over_scenes
from pipeline.io import load_inputs
from pipeline.runner import PipelineState, StageContext
from pipeline.scene import ObjectResult

REPO = Path(__file__).resolve().parents[1]
SECTION = "## Alignment (issue 7)"
TABLE_BEGIN, TABLE_END = "<!-- align_bench table -->", "<!-- /align_bench table -->"
PREP_STAGES = ("depth", "crops", "generate")


def _context(stage: str, config: PipelineConfig, work: Path) -> StageContext:
    return StageContext(stage, config, work, None, lambda *a, **k: None, lambda: None)


def run_stage(state: PipelineState, stage: str, backend: str, config: PipelineConfig, work: Path) -> float:
    """Run one stage backend on the state in place; returns the CPU seconds it took
    (this process, all threads: on a shared machine wall time also counts waiting)."""
    t = time.process_time()
    delta = registry.get(stage, backend).load()(state, _context(stage, config, work)) or {}
    for key, value in delta.items():
        setattr(state, key, value)
    return time.process_time() - t


def prepared_state(scene: Path, depth: str, config: PipelineConfig, work: Path) -> PipelineState:
    """The scene through depth, crops and the oracle generator."""
    inputs = load_inputs(str(scene), config=config.inputs)
    state = PipelineState(inputs=inputs)
    state.camera_height = float(inputs.camera_height or config.default_camera_height)
    state.objects = {i.name: ObjectResult(i.name, i.label) for i in inputs.instances}
    for stage, backend in zip(PREP_STAGES, (depth, "perspective", "oracle")):
        run_stage(state, stage, backend, config, work)
    return state


def ensure_scenes(folder: Path, count: int, seed: int) -> list[Path]:
    scenes = sorted(p for p in folder.glob("scene_*") if (p / "gt.json").is_file())
    if len(scenes) < count:
        subprocess.run(
            [
                sys.executable,
                "-m",
                "pipeline.cli",
                "synth",
                "--count",
                str(count),
                "--seed",
                str(seed),
                "--out",
                str(folder),
            ],
            check=True,
        )
        scenes = sorted(p for p in folder.glob("scene_*") if (p / "gt.json").is_file())
    return scenes[:count]


def bench(scenes: list[Path], aligners: list[str], depths: list[str], config: PipelineConfig, log=print) -> list[dict]:
    rows: dict[tuple, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for scene in scenes:
            truth = ground_truth(json.loads((scene / "gt.json").read_text()))
            for depth in depths:
                base = prepared_state(scene, depth, config, work)
                for aligner in aligners:
                    state = copy.deepcopy(base)
                    cpu_align = run_stage(state, "align", aligner, config, work)
                    for c2f in (False, True):
                        s = copy.deepcopy(state)
                        cpu = cpu_align + (run_stage(s, "refine", "render-compare-step", config, work) if c2f else 0.0)
                        run_stage(s, "physics", config.physics.backend, config, work)
                        m = scene_metrics_of(s.objects, truth)
                        secs = [
                            o.seconds.get("align", 0.0) + (o.seconds.get("refine", 0.0) if c2f else 0.0)
                            for o in s.objects.values()
                            if "align" in o.seconds
                        ]
                        key = (depth, aligner, c2f)
                        r = rows.setdefault(
                            key,
                            {
                                "depth": depth,
                                "aligner": aligner,
                                "c2f": c2f,
                                "scenes": [],
                                "names": [],
                                "seconds": [],
                                "cpu": 0.0,
                                "objects": 0,
                            },
                        )
                        r["scenes"].append(m)
                        r["names"].append(scene.name)
                        r["seconds"] += secs
                        r["cpu"] += cpu
                        r["objects"] += len(secs)
                        log(
                            f"{scene.name} {depth:12s} {aligner:15s} {'C2F' if c2f else '-  '} IoU-B {m.iou_b:.3f} "
                            f"F-O {m.f_score_o:.3f} CD-O {m.cd_o:.4f} failed {m.n_failed}/{m.n_objects} "
                            f"{np.mean(secs) if secs else math.nan:.2f} s/obj, CPU {cpu / max(len(secs), 1):.2f} s/obj"
                        )
    out = []
    for r in rows.values():
        mean = mean_over_scenes(r["scenes"])
        per_scene = [
            {
                "scene": n,
                "cd_o": m.cd_o,
                "cd_s": m.cd_s,
                "f_score_o": m.f_score_o,
                "f_score_s": m.f_score_s,
                "iou_b": m.iou_b,
                "n_failed": m.n_failed,
            }
            for n, m in zip(r["names"], r["scenes"])
        ]
        out.append(
            {
                "depth": r["depth"],
                "aligner": r["aligner"],
                "c2f": r["c2f"],
                **mean,
                "seconds_per_object": float(np.mean(r["seconds"])) if r["seconds"] else math.nan,
                "cpu_seconds_per_object": r["cpu"] / max(r["objects"], 1),
                "per_scene": per_scene,
            }
        )
    return out


def table(results: list[dict]) -> str:
    lines = [
        "| depth | aligner | C2F | CD-S | CD-O | F-Score-S | F-Score-O | IoU-B | failed | s / object "
        "| CPU s / object |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['depth']} | {r['aligner']} | {'yes' if r['c2f'] else 'no'} | {r['cd_s']:.4f} | "
            f"{r['cd_o']:.4f} | {r['f_score_s']:.3f} | {r['f_score_o']:.3f} | {r['iou_b']:.3f} | "
            f"{int(r['n_failed'])}/{int(r['n_objects'])} | {r['seconds_per_object']:.2f} | "
            f"{r['cpu_seconds_per_object']:.2f} |"
        )
    return "\n".join(lines)


def write_docs(table_text: str, path: Path = REPO / "docs" / "benchmarks.md") -> None:
    """Put the table into this benchmark's section of docs/benchmarks.md, between its
    table markers (the section's prose stays); create the section when missing. Other
    sections are left as they are."""
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    table_block = f"{TABLE_BEGIN}\n{table_text.strip()}\n{TABLE_END}"
    if TABLE_BEGIN in text and TABLE_END in text:
        head, rest = text.split(TABLE_BEGIN, 1)
        text = head + table_block + rest.split(TABLE_END, 1)[1]
    else:
        text = text.rstrip("\n") + f"\n\n{SECTION}\n\n`python bench/align_bench.py`\n\n{table_block}\n"
    path.write_text(text.rstrip("\n") + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default=str(Path(tempfile.gettempdir()) / "pano3d_align_bench"))
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--limit", type=int, default=None, help="first N scenes only")
    ap.add_argument("--aligners", nargs="+", default=["icp", "opt", "render-compare"])
    ap.add_argument("--depth", nargs="+", default=["gt", "floor-prior"])
    ap.add_argument("--set", action="append", default=[], help="config override, e.g. align.resolution=80")
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default 1: on a shared 2-core machine more threads only contend)",
    )
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--write-docs", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = load_config(None, args.set)
    scenes = ensure_scenes(Path(args.scenes), args.count, args.seed)[: args.limit]
    t0 = time.perf_counter()
    results = bench(scenes, args.aligners, args.depth, config)
    print(table(results))
    print(f"{len(scenes)} scenes in {time.perf_counter() - t0:.0f} s on {os.cpu_count()} cores")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.write_docs:
        write_docs(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
