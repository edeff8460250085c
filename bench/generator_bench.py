"""Leave-one-out retrieval benchmark of the `library` generator (issue 6).

On synthetic rooms (default: `pano3d synth --count 30 --seed 200`, made in --scenes if
missing), every visible instance is cropped like the pipeline does (crops stage
defaults) and ranked by the library generator with its label hidden:

- present: the whole library (less room structure) -> top-1 exact asset accuracy;
- removed: the ground-truth asset left out -> top-1 category accuracy (the catalogue
  `category`) and, for information, top-1 label accuracy;
- labelled: with the instance label, as `pano3d compose` runs -> exact accuracy.

Rooms are run as the generate stage runs them: every object ranked, then each ordered
with the room belief of the other objects' rankings (`pipeline.generators.context`);
--no-context adds a row without it. Time per object is its ranking, its share of the
room belief and the ordering and loading of its candidate meshes, with the template
cache already on disk and loaded (warm), wall clock and CPU time (the CPU time of all
threads, steadier than wall time on a shared machine). Also reported: the median world-yaw
error of the yaw hint on exact matches (symmetric objects count their flip as an
error), and the share of objects whose best score is below `generate.lift_below` (they
would get a depth-lift first). Instances whose crop the crops stage
rejects are counted and left out. --no-depth repeats the measurement without crop
depth (no size prior, no occlusion reasoning). --lift measures depth-lift on every
object: watertightness and the distance of its visible surface to the ground-truth
mesh (5,000 points on the lifted surface against 300,000 on the truth).

    python bench/generator_bench.py [--scenes /tmp/pano3d-bench/synth200] [--no-depth] [--no-context] [--lift]
        [--json out.json] [--rows rows.json]

--rows writes every object's top 3 with the asset present and removed, to analyse the
misses (on development rooms, not the rooms a figure is reported on).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial import cKDTree

from pipeline.assets import library_for
from pipeline.config import CropConfig, GenerateConfig
from pipeline.errors import Pano3DError
from pipeline.generators import LibraryGenerator, object_yaw
from pipeline.generators.depth_lift import lift_surface, thickness_prior
from pipeline.geometry.surface import sample_surface
from pipeline.stages.crops import crop_instance
from pipeline.stages.generate import room_beliefs


def ensure_scenes(folder: Path, count: int, seed: int) -> list[Path]:
    """The scene folders, rendered with `pano3d synth` when the folder holds none."""
    scenes = sorted(folder.glob("scene_*"))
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
        scenes = sorted(folder.glob("scene_*"))
    return scenes[:count]


def instance_views(scene: Path, crops: CropConfig) -> tuple[list[tuple[dict, object]], int]:
    """(gt instance, CropView) of every instance the crops stage accepts, and the rejected count."""
    gt = json.loads((scene / "gt.json").read_text())
    rgb = np.asarray(Image.open(scene / gt["panorama"]).convert("RGB"))
    depth = np.load(scene / "depth" / "pano.npy")
    views, rejected = [], 0
    for inst in gt["instances"]:
        mask = np.asarray(Image.open(scene / inst["mask"])) > 127
        try:
            views.append(
                (
                    {**inst, "scene": scene.name},
                    crop_instance(rgb, mask, depth, crops.size, crops.margin, crops.fill, gt["camera_height"]),
                )
            )
        except Pano3DError:
            rejected += 1
    return views, rejected


def _leave_one_out(gen: LibraryGenerator, ranked: dict[str, list], use_context: bool) -> dict:
    """Each object's room belief from the other objects' rankings, as the stage forms it
    (empty without context)."""
    return room_beliefs(gen, ranked) if use_context else {}


def rankings_without(
    gen: LibraryGenerator, objects: list[tuple[dict, object]], ranked: dict[str, list], asset: str, name: str
) -> dict[str, list]:
    """The room's rankings with `asset` out of the library, for object `name`'s removed
    condition: that object ranked again (its own ranking may hold the asset lower down,
    where the room context could lift it), the others ranked again where the asset was
    their best match (their vote), else as they were."""
    return {
        other["name"]: (
            gen.matches(view, None, exclude=[asset])
            if other["name"] == name or ranked[other["name"]][0].asset_id == asset
            else ranked[other["name"]]
        )
        for other, view in objects
    }


def measure(
    gen: LibraryGenerator,
    items: list[tuple[dict, object]],
    use_depth: bool,
    lift_below: float,
    rows: list[dict] | None = None,
    use_context: bool = True,
) -> dict:
    """The accuracies and times over `items`; with `rows`, one dict per object is appended
    (ground truth, the top 3 with the asset present and removed, with scores).

    Scene by scene, like the generate stage: every object is ranked, then ordered with
    the room belief of the other objects' rankings. With an object's asset removed, it
    is ranked again without it, and so are the others whose best match was that asset
    (the others' votes do not change)."""
    lib = gen.library
    exact = category = label = labelled = low_present = low_removed = 0
    seconds, cpu, yaw_errors = [], [], []
    scenes: dict[str, list[tuple[dict, object]]] = {}
    for inst, view in items:
        scenes.setdefault(inst["scene"], []).append(
            (inst, view if use_depth else dataclasses.replace(view, depth=None))
        )
    for objects in scenes.values():
        # present, timed as the stage runs it: rank all, then order and load each object's candidates
        ranked, spent, spent_cpu = {}, {}, {}
        for inst, view in objects:
            t, c = time.perf_counter(), time.process_time()
            ranked[inst["name"]] = gen.matches(view, None)
            spent[inst["name"]], spent_cpu[inst["name"]] = time.perf_counter() - t, time.process_time() - c
        t, c = time.perf_counter(), time.process_time()
        beliefs = _leave_one_out(gen, ranked, use_context)
        shared, shared_cpu = (time.perf_counter() - t) / len(objects), (time.process_time() - c) / len(objects)
        labelled_ranked = {inst["name"]: gen.matches(view, inst["label"]) for inst, view in objects}
        labelled_beliefs = _leave_one_out(gen, labelled_ranked, use_context)
        for inst, view in objects:
            name, asset = inst["name"], inst["asset"]
            t, c = time.perf_counter(), time.process_time()
            best = gen.assets(ranked[name], beliefs.get(name))[0]
            seconds.append(spent[name] + shared + time.perf_counter() - t)
            cpu.append(spent_cpu[name] + shared_cpu + time.process_time() - c)
            low_present += best.score < lift_below
            if best.hints["asset_id"] == asset:
                exact += 1
                yaw = object_yaw(view, best.hints["yaw_deg"]) - inst["box"]["yaw"]
                yaw_errors.append(abs(math.degrees(math.remainder(yaw, 2 * math.pi))))
            without = rankings_without(gen, objects, ranked, asset, name)
            removed = gen.assets(without[name], _leave_one_out(gen, without, use_context).get(name))
            other = removed[0].hints["asset_id"]
            low_removed += removed[0].score < lift_below
            if rows is not None:
                rows.append(
                    {
                        "scene": inst["scene"],
                        "instance": name,
                        "asset": asset,
                        "category": lib.entry(asset).category,
                        "present": [[m.asset_id, round(m.score, 4)] for m in ranked[name][:3]],
                        "rank_present": [m.asset_id for m in ranked[name]].index(asset),
                        "chosen_present": best.hints["asset_id"],
                        "removed": [
                            [m.asset_id, lib.entry(m.asset_id).category, round(m.score, 4)] for m in without[name][:3]
                        ],
                        "chosen_removed": other,
                    }
                )
            category += lib.entry(other).category == lib.entry(asset).category
            label += lib.entry(other).label == lib.entry(asset).label
            chosen = gen.assets(labelled_ranked[name], labelled_beliefs.get(name))[0]
            labelled += chosen.hints["asset_id"] == asset
    n = len(items)
    return {
        "objects": n,
        "exact_present": exact / n,
        "category_removed": category / n,
        "label_removed": label / n,
        "exact_labelled": labelled / n,
        "seconds_median": statistics.median(seconds),
        "seconds_mean": statistics.fmean(seconds),
        "seconds_p90": float(np.quantile(seconds, 0.9)),
        "cpu_seconds_median": statistics.median(cpu),
        "yaw_error_median_deg": statistics.median(yaw_errors),
        "below_lift_present": low_present / n,
        "below_lift_removed": low_removed / n,
    }


def measure_lift(items: list[tuple[dict, object]]) -> dict:
    """Depth-lift on every object: watertight share and the visible surface's distance to the truth."""
    lib = library_for(None)
    fraction = GenerateConfig().lift_thickness
    watertight, medians, seconds = 0, [], []
    for inst, view in items:
        t = time.perf_counter()
        closed, n_front, _ = lift_surface(view, thickness_prior(lib, inst["label"]), fraction)
        seconds.append(time.perf_counter() - t)
        watertight += closed.is_watertight and closed.is_winding_consistent
        front = trimesh.Trimesh(closed.vertices, closed.faces[:n_front], process=False)
        truth = lib.load(inst["asset"])
        truth.apply_transform(np.asarray(inst["T"]))
        d, _ = cKDTree(sample_surface(truth, 300_000).points).query(sample_surface(front, 5000).points)
        medians.append(float(np.median(d)))
    return {
        "objects": len(items),
        "watertight": watertight / len(items),
        "median_of_medians_mm": 1000 * statistics.median(medians),
        "p90_of_medians_mm": 1000 * float(np.quantile(medians, 0.9)),
        "max_median_mm": 1000 * max(medians),
        "seconds_median": statistics.median(seconds),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="/tmp/pano3d-bench/synth200", help="folder of synthetic scenes")
    ap.add_argument("--count", type=int, default=30)
    ap.add_argument("--seed", type=int, default=200)
    ap.add_argument("--no-depth", action="store_true", help="also measure without crop depth")
    ap.add_argument("--no-context", action="store_true", help="also measure without the room context")
    ap.add_argument("--lift", action="store_true", help="also measure depth-lift on every object")
    ap.add_argument("--json", help="write the numbers to this file")
    ap.add_argument("--rows", help="write every object's rankings (with depth) to this JSON file, for analysis")
    args = ap.parse_args()

    scenes = ensure_scenes(Path(args.scenes), args.count, args.seed)
    items, rejected = [], 0
    for scene in scenes:
        views, r = instance_views(scene, CropConfig())
        items += views
        rejected += r
    t = time.perf_counter()
    gen = LibraryGenerator(library_for(None)).prepare()
    load_s = time.perf_counter() - t
    gen.generate(items[0][1], None, 0)  # warm-up: imports, first BVHs
    lift_below = GenerateConfig().lift_below
    rows: list[dict] | None = [] if args.rows else None
    results: dict[str, dict] = {"with depth": measure(gen, items, True, lift_below, rows)}
    if args.no_context:
        results["with depth, no room context"] = measure(gen, items, True, lift_below, use_context=False)
    if rows is not None:
        Path(args.rows).write_text(json.dumps(rows, indent=1))
    if args.no_depth:
        results["without depth"] = measure(gen, items, False, lift_below)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
        f"{os.getloadavg()[0]:.1f}; "
        f"{len(scenes)} scenes, {len(items)} objects, {rejected} rejected by the crops stage; "
        f"templates loaded in {load_s:.2f} s"
    )
    print(
        "| condition | objects | exact, asset present | category, asset removed | label, asset removed "
        "| exact, labelled | s/object median | mean | p90 | CPU s/object median | yaw error median (deg) "
        f"| score < {lift_below}: present | removed |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in results.items():
        print(
            f"| {name} | {r['objects']} | {r['exact_present']:.3f} | {r['category_removed']:.3f} | "
            f"{r['label_removed']:.3f} | {r['exact_labelled']:.3f} | {r['seconds_median']:.3f} | "
            f"{r['seconds_mean']:.3f} | {r['seconds_p90']:.3f} | {r['cpu_seconds_median']:.3f} | "
            f"{r['yaw_error_median_deg']:.1f} | "
            f"{r['below_lift_present']:.3f} | {r['below_lift_removed']:.3f} |"
        )
    if args.lift:
        r = results["depth-lift"] = measure_lift(items)
        print(
            f"\ndepth-lift: {r['objects']} objects, watertight {r['watertight']:.3f}; visible surface to the "
            f"ground truth, per-object median distance: median {r['median_of_medians_mm']:.1f} mm, "
            f"p90 {r['p90_of_medians_mm']:.1f} mm, max {r['max_median_mm']:.1f} mm; "
            f"{r['seconds_median']:.3f} s/object median"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"rejected": rejected, **results}, indent=1))


if __name__ == "__main__":
    main()
