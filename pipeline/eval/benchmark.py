"""The benchmark behind ``pano3d bench``: the paper's Table 1 on synthetic ground truth.

Every scene folder (``pano3d synth`` output: panorama, ground-truth masks, depth,
gt.json) is run through the pipeline's stages up to physics once per method, with the
ground-truth masks. A *method* is a named pipeline configuration (`BUILTIN_METHODS`, or
the user's YAML file or overrides), plus the `pseudo-geometry` row: the generated asset
fitted to its ground-truth mesh (`pipeline.align.pseudo_geometry.fit_to_mesh`), the upper
bound of any placement that keeps the generated shape. Methods of one scene share a
checkpoint folder, so the stages they have in common (depth, crops, generate) run once
per scene. Every placed object is scored against gt.json with `pipeline.eval.metrics`
(conventions section 8); results are per object, per scene and means over scenes,
with the wall seconds of every stage.

A scene whose pipeline raises is recorded as failed (with the message) and left out of
the means; the other scenes are scored. Results are deterministic for the same scenes
and settings (only the seconds differ between runs).
"""

from __future__ import annotations

import json
import math
import os
import platform
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import Pano3DError
from pipeline.threads import DEFAULT_THREADS

PSEUDO = "pseudo-geometry"

#: Built-in methods: config overrides on top of the defaults. Every method keeps the
#: default contact physics; the baselines run without C2F, as in the paper's Table 1.
BUILTIN_METHODS: dict[str, list[str]] = {
    "icp": ["align.backend=icp", "refine.backend=none"],
    "opt": ["align.backend=opt", "refine.backend=none"],
    "render-compare": ["align.backend=render-compare", "refine.backend=none"],
    "render-compare+c2f": ["align.backend=render-compare", "refine.backend=render-compare-step"],
    # Alignment-VGGT (issue 21; the shipped checkpoint unless align.avggt_weights says otherwise):
    # feed-forward alone, with the paper's C2F, and as render-compare's hypotheses, on the
    # default budget and on the small one its placements allow (one hypothesis refined, 8
    # Adam steps, no C2F: docs/benchmarks.md, "Alignment-VGGT rows of Table 1").
    "a-vggt": ["align.backend=a-vggt", "refine.backend=none"],
    "a-vggt+c2f": ["align.backend=a-vggt", "refine.backend=render-compare-step"],
    "render-compare+c2f/a-vggt-init": [
        "align.backend=render-compare",
        "align.init=a-vggt",
        "refine.backend=render-compare-step",
    ],
    "render-compare/a-vggt-init": [
        "align.backend=render-compare",
        "align.init=a-vggt",
        "align.keep=1",
        "align.iterations=8",
        "refine.backend=none",
    ],
    PSEUDO: [],
}
DEFAULT_METHODS = ("icp", "opt", "render-compare", "render-compare+c2f", PSEUDO)
#: --generator -> generate backend.
GENERATORS = {"oracle": "oracle", "library": "library", "library-loo": "library-loo"}
#: --depth -> depth backend ("given": the scene's depth file, as a user's input would be).
DEPTHS = {"gt": "gt", "floor-prior": "floor-prior", "given": "given"}
#: The stages a bench run times (the rest of the pipeline does not change a placement).
STAGES = ("depth", "crops", "generate", "align", "refine", "physics")
METRICS = ("cd_s", "cd_o", "f_score_s", "f_score_o", "iou_b")


@dataclass(frozen=True)
class Method:
    """A named pipeline configuration: a YAML file (or None) and --set overrides."""

    name: str
    overrides: tuple[str, ...] = ()
    config_file: str | None = None

    @property
    def is_pseudo(self) -> bool:
        return self.name == PSEUDO


def parse_method(text: str) -> Method:
    """ "NAME" (built-in), "NAME=BUILTIN", "NAME=file.yaml" or "NAME=key=value,key=value"."""
    name, sep, spec = text.partition("=")
    name = name.strip()
    if not name:
        raise Pano3DError(f"--methods expects NAME or NAME=CONFIG, got {text!r}")
    if not sep:
        if name not in BUILTIN_METHODS:
            raise Pano3DError(
                f"unknown method {name!r}: built-in methods are {', '.join(BUILTIN_METHODS)}; "
                "define your own as NAME=config.yaml or NAME=align.backend=icp,refine.backend=none"
            )
        return Method(name, tuple(BUILTIN_METHODS[name]))
    spec = spec.strip()
    if spec in BUILTIN_METHODS:
        if spec == PSEUDO:
            return Method(PSEUDO)
        return Method(name, tuple(BUILTIN_METHODS[spec]))
    if spec.endswith((".yaml", ".yml")) or Path(spec).is_file():
        if not Path(spec).is_file():
            raise Pano3DError(f"method {name!r}: config file {spec} does not exist")
        return Method(name, (), spec)
    overrides = tuple(p.strip() for p in spec.split(",") if p.strip())
    if not overrides or any("=" not in p for p in overrides):
        raise Pano3DError(
            f"method {name!r}: expected a built-in method, a YAML file or key=value overrides "
            f"separated by commas, got {spec!r}"
        )
    return Method(name, overrides)


@dataclass
class BenchSettings:
    """What every method of a run shares: depth source, generator, common overrides."""

    depth: str = "gt"
    generator: str = "oracle"
    overrides: tuple[str, ...] = ()
    config_file: str | None = None
    threads: int = DEFAULT_THREADS

    def __post_init__(self):
        if self.depth not in DEPTHS:
            raise Pano3DError(f"--depth must be one of {', '.join(DEPTHS)}, got {self.depth!r}")
        if self.generator not in GENERATORS:
            raise Pano3DError(f"--generator must be one of {', '.join(GENERATORS)}, got {self.generator!r}")

    @property
    def camera_height(self) -> str:
        """Where the methods' camera height comes from: without depth (`floor-prior`) the
        depth stage measures it from the image (the room layout), as it must for a real
        photo, and gt.json's is hidden; with a depth map it is gt.json's (measuring it
        from the rendered depth's floor gives the same to the millimetre)."""
        return "image" if self.depth == "floor-prior" else "gt.json"

    def config(self, method: Method):
        """The method's PipelineConfig: file, then the common overrides, the bench's depth
        and generator, then the method's own overrides (so a method may change anything)."""
        from pipeline.config import load_config

        overrides = [
            *self.overrides,
            f"depth.backend={DEPTHS[self.depth]}",
            f"generate.backend={GENERATORS[self.generator]}",
            *method.overrides,
        ]
        return load_config(method.config_file or self.config_file, overrides)


# --- one scene -----------------------------------------------------------------------


@dataclass
class _Truth:
    names: list[str]
    points: list[np.ndarray]
    boxes: list
    meshes: list
    info: list[dict]


def ground_truth(gt: dict) -> _Truth:
    """World surface points (10,000 per object, conventions section 8), oriented boxes,
    world meshes and per-object facts (label, asset, distance, occlusion) of gt.json."""
    from pipeline.assets import AssetLibrary
    from pipeline.eval.metrics import N_POINTS
    from pipeline.geometry.boxes import OrientedBox
    from pipeline.geometry.surface import sample_surface
    from pipeline.geometry.transforms import transform_points

    lib = AssetLibrary.default()
    t = _Truth([], [], [], [], [])
    for inst in gt["instances"]:
        T = np.asarray(inst["T"], dtype=np.float64)
        mesh = lib.load(inst["asset"])
        world = mesh.copy()
        world.apply_transform(T)
        b = inst["box"]
        t.names.append(inst["name"])
        t.points.append(transform_points(T, sample_surface(mesh, N_POINTS, seed=0).points))
        t.boxes.append(OrientedBox(tuple(b["centre"]), tuple(b["extents"]), float(b["yaw"])))
        t.meshes.append(world)
        t.info.append(
            {
                "label": inst["label"],
                "gt_asset": inst["asset"],
                "distance_m": float(np.linalg.norm(b["centre"][:2])),
                "occluded_fraction": float(inst.get("occluded_fraction", 0.0)),
            }
        )
    return t


def _finite(x):
    """NaN / inf -> None, for strict JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def scene_metrics_of(objects: dict, truth: _Truth):
    """pipeline.eval.metrics.SceneMetrics of ObjectResults (by name) against the truth; an
    object that is missing or not placed counts as failed."""
    from pipeline.eval.metrics import N_POINTS, scene_metrics
    from pipeline.geometry.boxes import OrientedBox, oriented_box_of_mesh
    from pipeline.geometry.surface import sample_surface
    from pipeline.geometry.transforms import transform_points

    pred_points: list[np.ndarray | None] = []
    pred_boxes: list[OrientedBox | None] = []
    for name in truth.names:
        obj = objects.get(name)
        if obj is None or obj.status != "placed" or obj.T is None or obj.asset is None or obj.asset.mesh is None:
            pred_points.append(None)
            pred_boxes.append(None)
            continue
        pred_points.append(transform_points(obj.T, sample_surface(obj.asset.mesh, N_POINTS, seed=0).points))
        pred_boxes.append(oriented_box_of_mesh(obj.asset.mesh, obj.T))
    return scene_metrics(pred_points, truth.points, pred_boxes, truth.boxes)


def score(objects: dict, truth: _Truth, skipped: dict[str, str] | None = None) -> dict:
    """Scene and per-object metrics of placed ObjectResults (by name) against the truth;
    `skipped`: instances input validation dropped, with the reason (they count as failed)."""
    m = scene_metrics_of(objects, truth)
    per_object = []
    for name, info, om in zip(truth.names, truth.info, m.objects):
        obj = objects.get(name)
        per_object.append(
            {
                "name": name,
                **info,
                "source": obj.asset.source if obj is not None and obj.asset is not None else None,
                "status": "placed" if om.placed else "failed",
                "error": None
                if om.placed
                else (
                    obj.error if obj is not None else f"input: {(skipped or {}).get(name, 'not among the instances')}"
                ),
                "cd": _finite(om.chamfer),
                "f_score": om.f_score,
                "precision": om.precision,
                "recall": om.recall,
                "iou_b": om.iou,
                "T": np.round(obj.world_T(), 6).tolist() if om.placed and obj is not None else None,
                "seconds": {k: round(v, 4) for k, v in (obj.seconds if obj is not None else {}).items()},
            }
        )
    return {
        "metrics": {
            "cd_s": _finite(m.cd_s),
            "cd_o": _finite(m.cd_o),
            "f_score_s": m.f_score_s,
            "f_score_o": m.f_score_o,
            "iou_b": m.iou_b,
            "n_objects": m.n_objects,
            "n_failed": m.n_failed,
        },
        "objects": per_object,
    }


def _pseudo_geometry(state, truth: _Truth, seed: int, device: str) -> float:
    """Place every generated asset by its pseudo-geometry fit to the ground-truth mesh
    on `device` (the config's setting; the objects' T and history record it); returns
    the seconds it took."""
    from pipeline.align.pseudo_geometry import fit_to_mesh
    from pipeline.device import resolve_device

    on = resolve_device(device)

    t0 = time.perf_counter()
    meshes = dict(zip(truth.names, truth.meshes))
    for obj in state.objects.values():
        if obj.status == "failed" or obj.asset is None or obj.asset.mesh is None or obj.name not in meshes:
            continue
        t = time.perf_counter()
        try:
            fit = fit_to_mesh(obj.asset.mesh, meshes[obj.name], seed=seed, device=on)
            obj.place(PSEUDO, fit.T, chamfer=fit.loss)
        except Pano3DError as exc:
            obj.fail(PSEUDO, str(exc))
        obj.seconds[PSEUDO] = round(time.perf_counter() - t, 4)
    return round(time.perf_counter() - t0, 4)


def run_scene(
    scene: str | Path, methods: list[Method], settings: BenchSettings, log: Callable[[str], None] | None = None
) -> dict:
    """Every method on one scene folder: {"scene", "status", "error", "methods": {name:
    {"status", "error", "metrics", "seconds", "objects"}}}. Never raises for a scene
    problem: a failure is recorded (per method, or for the scene when it cannot load)."""
    import copy
    import dataclasses

    from pipeline.io import load_inputs
    from pipeline.runner import Pipeline

    scene = Path(scene)
    out: dict = {"scene": scene.name, "path": str(scene), "status": "ok", "error": None, "methods": {}}
    try:
        configs = {m.name: settings.config(m) for m in methods}
        inputs = load_inputs(str(scene), config=next(iter(configs.values())).inputs)
        if not inputs.gt or "instances" not in inputs.gt:
            raise Pano3DError(
                f"{scene} has no gt.json with instances: pano3d bench needs synthetic scene folders (pano3d synth)"
            )
        truth = ground_truth(inputs.gt)
        if settings.camera_height == "image":
            inputs = dataclasses.replace(inputs, camera_height=None)
    except Exception as exc:  # a broken scene is a result, not a crash of the whole run
        out.update(status="failed", error=_message(exc))
        return out
    with tempfile.TemporaryDirectory(prefix="pano3d-bench-") as tmp:
        for method in methods:
            t0 = time.perf_counter()
            try:
                pipeline = Pipeline(configs[method.name])
                until = "generate" if method.is_pseudo else STAGES[-1]
                state, seconds = pipeline.run_stages(copy.deepcopy(inputs), tmp, until=until)
                if method.is_pseudo:
                    seconds = {
                        **seconds,
                        PSEUDO: _pseudo_geometry(state, truth, configs[method.name].seed, configs[method.name].device),
                    }
                result = {
                    "status": "ok",
                    "error": None,
                    **score(state.objects, truth, dict(inputs.skipped)),
                    "seconds": {k: round(v, 4) for k, v in seconds.items()},
                }
            except Exception as exc:  # recorded; the other methods and scenes go on
                result = {"status": "failed", "error": _message(exc)}
                out.update(status="failed", error=out["error"] or f"{method.name}: {_message(exc)}")
            out["methods"][method.name] = result
            if log:
                m = result.get("metrics")
                what = (
                    f"IoU-B {m['iou_b']:.3f} F-O {m['f_score_o']:.3f} failed {m['n_failed']}/{m['n_objects']}"
                    if m
                    else f"FAILED {result['error']}"
                )
                log(f"{scene.name} {method.name}: {what} ({time.perf_counter() - t0:.1f} s)")
    return out


def _message(exc: Exception) -> str:
    if isinstance(exc, Pano3DError):
        return str(exc)
    last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    where = f" (at {Path(last.filename).name}:{last.lineno})" if last else ""
    return f"{type(exc).__name__}: {exc}{where}"


# --- the whole set -------------------------------------------------------------------


def _worker_init(threads: int, parent: int | None = None) -> None:
    """Per process: torch threads, and (in a worker) exit when the parent is gone, so a
    killed `pano3d bench` leaves no orphans computing on."""
    import threading

    from pipeline.threads import set_threads

    set_threads(threads)
    if parent is not None:

        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def _scene_task(args) -> dict:
    scene, methods, settings = args
    return run_scene(scene, methods, settings)


def _fingerprint(scene: Path, methods: list[Method], settings: BenchSettings) -> str:
    """What a scene's result depends on: the package version, the settings and methods
    (config files by content) and the scene's gt.json (which names its seed)."""
    import hashlib

    from pipeline import __version__

    def text(path):
        return Path(path).read_text() if path else None

    spec = {
        "version": __version__,
        "depth": settings.depth,
        "camera_height": settings.camera_height,
        "generator": settings.generator,
        "overrides": list(settings.overrides),
        "config": text(settings.config_file),
        "methods": [[m.name, list(m.overrides), text(m.config_file)] for m in methods],
    }
    h = hashlib.sha256(json.dumps(spec, sort_keys=True).encode())
    try:
        h.update((scene / "gt.json").read_bytes())
    except OSError:
        h.update(b"no gt.json")
    return h.hexdigest()


def _kept(parts: Path | None, scene: Path, fingerprint: str) -> dict | None:
    if parts is None:
        return None
    try:
        saved = json.loads((parts / f"{scene.name}.json").read_text())
    except (OSError, ValueError):
        return None
    return saved.get("result") if saved.get("fingerprint") == fingerprint else None


def _keep(parts: Path | None, scene: Path, fingerprint: str, result: dict) -> None:
    if parts is None or result.get("status") != "ok":
        return  # failed scenes run again next time
    parts.mkdir(parents=True, exist_ok=True)
    write_json({"fingerprint": fingerprint, "result": result}, parts / f"{scene.name}.json")


def run_bench(
    scenes: list[Path],
    methods: list[Method],
    settings: BenchSettings,
    jobs: int = 1,
    progress: Callable[[int, int, dict, bool], None] | None = None,
    parts: str | Path | None = None,
) -> dict:
    """Run every scene (in `jobs` processes) and summarise; `progress(done, total,
    scene_result, kept)` after each scene. `parts`: a folder where each finished scene's
    result is saved as it completes; a rerun with the same folder and settings keeps
    those (kept=True) and runs only the rest, so an interrupted run loses at most the
    scenes in flight. Returns the results document (see `summarise`)."""
    if not scenes:
        raise Pano3DError("no scene folders to benchmark")
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise Pano3DError(f"method names must be unique, got {', '.join(names)}")
    for m in methods:
        settings.config(m)  # a bad override fails now, not once per scene
    parts = Path(parts) if parts is not None else None
    t0 = time.perf_counter()
    scenes = [Path(s) for s in scenes]
    prints = [_fingerprint(s, methods, settings) for s in scenes]
    results: list[dict] = [_kept(parts, s, f) for s, f in zip(scenes, prints)]  # type: ignore[misc]
    todo = [k for k, r in enumerate(results) if r is None]
    done = 0
    for r in results:
        if r is not None:
            done += 1
            if progress:
                progress(done, len(scenes), r, True)

    def finished(k: int, result: dict) -> None:
        nonlocal done
        results[k] = result
        _keep(parts, scenes[k], prints[k], result)
        done += 1
        if progress:
            progress(done, len(scenes), result, False)

    if jobs <= 1 or len(todo) <= 1:
        _worker_init(settings.threads)
        for k in todo:
            finished(k, _scene_task((str(scenes[k]), methods, settings)))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: a forked torch process can hang in its thread pool
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            max_workers=jobs, mp_context=ctx, initializer=_worker_init, initargs=(settings.threads, os.getpid())
        ) as pool:
            futures = {pool.submit(_scene_task, (str(scenes[k]), methods, settings)): k for k in todo}
            for fut in as_completed(futures):
                k = futures[fut]
                try:
                    result = fut.result()
                except Exception as exc:  # the worker process itself died
                    result = {
                        "scene": scenes[k].name,
                        "path": str(scenes[k]),
                        "status": "failed",
                        "error": _message(exc),
                        "methods": {},
                    }
                finished(k, result)
    return summarise(results, methods, settings, time.perf_counter() - t0, jobs)


def _mean(values) -> float | None:
    values = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(values)) if values else None


def summarise(
    scenes: list[dict], methods: list[Method], settings: BenchSettings, wall_seconds: float, jobs: int
) -> dict:
    """The results document: meta (machine, settings), per-method means over the
    scenes the method completed (metrics, failures, seconds per stage and per object)
    and the per-scene results."""
    import torch

    from pipeline import __version__

    summary = {}
    for method in methods:
        done = [
            s["methods"][method.name]
            for s in scenes
            if method.name in s.get("methods", {}) and s["methods"][method.name]["status"] == "ok"
        ]
        objects = [o for r in done for o in r["objects"]]
        n_obj = len(objects)
        stage_names = [st for st in (*STAGES, PSEUDO) if any(st in r["seconds"] for r in done)]
        per_stage = {
            st: (sum(r["seconds"].get(st, 0.0) for r in done) / n_obj if n_obj else None) for st in stage_names
        }
        summary[method.name] = {
            "overrides": list(method.overrides),
            "config_file": method.config_file,
            "scenes": len(done),
            "failed_scenes": len(scenes) - len(done),
            "objects": n_obj,
            "failed_objects": sum(o["status"] == "failed" for o in objects),
            **{k: _mean(r["metrics"][k] for r in done) for k in METRICS},
            "seconds_per_object": per_stage,
            "total_seconds_per_object": sum(v for v in per_stage.values() if v is not None) if n_obj else None,
            "seconds_per_scene": _mean(sum(r["seconds"].values()) for r in done),
        }
    return {
        "format": "pano3d-bench",
        "version": 1,
        "meta": {
            "pano3d": __version__,
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "python": platform.python_version(),
            "torch": torch.__version__,
            "torch_threads": settings.threads,
            "jobs": jobs,
            "load_average": [round(x, 2) for x in os.getloadavg()],
            "wall_seconds": round(wall_seconds, 1),
            "depth": settings.depth,
            "camera_height": settings.camera_height,
            "generator": settings.generator,
            "overrides": list(settings.overrides),
            "config_file": settings.config_file,
            "scenes": len(scenes),
            "failed_scenes": sum(s["status"] != "ok" for s in scenes),
        },
        "methods": summary,
        "scenes": scenes,
    }


# --- reports -------------------------------------------------------------------------


def _fmt(v, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


#: meta["camera_height"] -> the words of the report (results written before it: gt.json).
_HEIGHT_FROM = {"image": "the image, gt.json's hidden", "gt.json": "gt.json"}


def markdown(results: dict) -> str:
    """Table 1 (CD-S, CD-O, F-Score-S, F-Score-O, IoU-B) and the runtime table."""
    meta, methods = results["meta"], results["methods"]
    lines = [
        f"Depth `{meta['depth']}` (camera height from {_HEIGHT_FROM[meta.get('camera_height', 'gt.json')]}), "
        f"generator `{meta['generator']}`, {meta['scenes']} scenes "
        f"({meta['failed_scenes']} failed); {meta['machine']}, {meta['jobs']} job(s), torch "
        f"{meta['torch_threads']} thread(s); {meta['wall_seconds']:.0f} s wall; {meta['date']}.",
        "",
        "| Method | CD-S ↓ | CD-O ↓ | F-Score-S ↑ | F-Score-O ↑ | IoU-B ↑ | failed objects | failed scenes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, m in methods.items():
        lines.append(
            f"| {name} | {_fmt(m['cd_s'], 4)} | {_fmt(m['cd_o'], 4)} | {_fmt(m['f_score_s'], 3)} | "
            f"{_fmt(m['f_score_o'], 3)} | {_fmt(m['iou_b'], 3)} | {m['failed_objects']}/{m['objects']} | "
            f"{m['failed_scenes']} |"
        )
    stages = [st for st in (*STAGES, PSEUDO) if any(st in m["seconds_per_object"] for m in methods.values())]
    lines += [
        "",
        "Seconds per object (wall, each stage's time over the scene's objects; stages shared by "
        "methods ran once per scene and are counted in each):",
        "",
        "| Method | " + " | ".join(stages) + " | total |",
        "|---|" + "---|" * (len(stages) + 1),
    ]
    for name, m in methods.items():
        cells = [_fmt(m["seconds_per_object"].get(st), 2) for st in stages]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {_fmt(m['total_seconds_per_object'], 2)} |")
    return "\n".join(lines) + "\n"


def plots(results: dict, folder: str | Path) -> list[Path]:
    """PNG plots: per-scene IoU-B per method, object IoU-B against distance and against
    occlusion. Needs matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise Pano3DError("--plots needs matplotlib: pip install 'pano3dcomposer[bench]' (or matplotlib)") from None
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = list(results["methods"])
    ok = [s for s in results["scenes"] if s.get("methods")]

    def runs(name):
        return [s["methods"][name] for s in ok if s["methods"].get(name, {}).get("status") == "ok"]

    written = []
    fig, ax = plt.subplots(figsize=(1.6 * len(names) + 2, 4))
    ax.boxplot([[r["metrics"]["iou_b"] for r in runs(n)] or [0.0] for n in names])
    ax.set_xticks(range(1, len(names) + 1), names, rotation=20)
    ax.set_ylabel("IoU-B per scene")
    ax.set_title(f"depth {results['meta']['depth']}, generator {results['meta']['generator']}")
    fig.tight_layout()
    written.append(folder / "iou_b_per_scene.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)
    for key, label, bins in (
        ("distance_m", "distance from the camera (m)", np.linspace(0, 6, 7)),
        ("occluded_fraction", "occluded fraction", np.linspace(0, 1, 6)),
    ):
        fig, ax = plt.subplots(figsize=(6, 4))
        for n in names:
            objs = [o for r in runs(n) for o in r["objects"]]
            x = np.array([o[key] for o in objs])
            y = np.array([o["iou_b"] for o in objs])
            centres, means = [], []
            for lo, hi in zip(bins[:-1], bins[1:]):
                sel = (x >= lo) & (x < hi)
                if sel.any():
                    centres.append((lo + hi) / 2)
                    means.append(y[sel].mean())
            ax.plot(centres, means, marker="o", label=n)
        ax.set_xlabel(label)
        ax.set_ylabel("mean object IoU-B")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=8)
        fig.tight_layout()
        written.append(folder / f"iou_b_vs_{key.split('_')[0]}.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    return written


def write_json(results: dict, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(results, indent=1, allow_nan=False))
    os.replace(tmp, path)


def write_doc_section(path: Path, section: str, text: str) -> None:
    """Replace the section headed `section` (a "## ..." line, up to the next "## ") of the
    markdown file `path` with `text`, or append it; the rest of the file is kept."""
    import re

    doc = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"^{re.escape(section)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(doc):
        doc = pattern.sub(lambda _: text.rstrip("\n") + "\n\n", doc)
    else:
        doc = doc.rstrip("\n") + "\n\n" + text
    path.write_text(doc.rstrip("\n") + "\n")
