"""`pano3d bench --views N`: fused scenes against the better single view (issue 24).

Every scene is a `pano3d synth --views N` room; for each method it is composed fused
(`compose.compose_views`, stopped after physics) twice: with poses.json's poses
("given") and with every view registered from the images ("estimated"; registration
uses the views' camera heights as `views.view_height` finds them).
The two fused runs share the per-view checkpoints. Each view's own single-view
placements (after physics, moved into the reference frame by the true pose) are scored
too: the per-view runs' where the heights are known (`gt`: the fused runs use them
unchanged), a run of the view alone with `floor-prior` (the fused runs share the
views' measured heights, `compose.shared_heights`; alone, a view has only its own).
"better single" is, per scene, the view with the higher IoU-B. With `floor-prior`
no height is known: gt.json's are hidden and the depth files left out, so
registration assumes `default_camera_height` for view 0 and derives the others' from
their registered z (level cameras), and the scale of poses and heights together
comes from the heights the depth stages measure. Every score is
`pipeline.eval.benchmark.score` against gt.json (world = view 0's frame). A method or
a registration that fails is recorded with its message.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline.eval.benchmark import BenchSettings, Method, _message, ground_truth, score


def _pose_error(est: np.ndarray, true: np.ndarray) -> dict[str, float]:
    chord = float(np.linalg.norm(est[:3, :3] - true[:3, :3])) / (2.0 * math.sqrt(2.0))
    return {
        "rotation_deg": round(math.degrees(2.0 * math.asin(min(1.0, chord))), 3),
        "translation_cm": round(100.0 * float(np.linalg.norm(est[:3, 3] - true[:3, 3])), 2),
    }


def _alone(view, config, workdir: Path, gt: dict) -> dict:
    """One view's objects from its own single-view run (its own camera height), after physics."""
    from pipeline.multiview.compose import view_inputs
    from pipeline.runner import Pipeline

    state, _ = Pipeline(config).run_stages(view_inputs(view, None, config, workdir, gt), workdir, until="physics")
    return state.objects


def run_views_scene(
    scene: str | Path, methods: list[Method], settings: BenchSettings, log: Callable[[str], None] | None = None
) -> dict:
    """{"scene", "status", "error", "methods": {name: {"views": {view: metrics},
    "better_single": iou_b, "given": metrics, "estimated": metrics | None,
    "estimated_error", "poses": {view: errors}, "seconds"}}}."""
    from pipeline.errors import Pano3DError
    from pipeline.multiview.compose import compose_views
    from pipeline.multiview.views import scan_views

    scene = Path(scene)
    out: dict = {"scene": scene.name, "status": "ok", "error": None, "methods": {}}
    try:
        folder = scan_views(scene)
        gt = json.loads((scene / "gt.json").read_text())
        if len(folder.views) < 2 or not all(n in folder.poses for n in folder.names) or "instances" not in gt:
            raise Pano3DError(f"{scene} is not a multi-view synthetic room (pano3d synth --views N)")
        truth = ground_truth(gt)
        ref = np.linalg.inv(folder.poses[folder.names[0]])
        true = {n: ref @ folder.poses[n] for n in folder.names}
        if settings.camera_height == "image":  # nothing may tell the heights: no gt.json's, no depth file's
            folder = replace(folder, views=[replace(v, camera_height=None, depth=None) for v in folder.views])
    except Exception as exc:
        out.update(status="failed", error=_message(exc))
        return out
    for method in methods:
        t0 = time.perf_counter()
        row: dict = {"status": "ok", "error": None}
        try:
            config = settings.config(method)
            with tempfile.TemporaryDirectory(prefix="pano3d-bench-views-") as tmp:
                given, runs = compose_views(folder, config, tmp, until="physics")
                row["given"] = score({o.name: o for o in given.objects}, truth)["metrics"]
                alone = {r.view.name: r.state.objects for r in runs}
                if settings.camera_height == "image":  # the fused runs' heights are shared: each view's own run
                    alone = {v.name: _alone(v, config, Path(tmp) / f"alone-{v.name}", gt) for v in folder.views}
                row["views"] = {
                    name: score(
                        {n: replace(o, T=None if o.T is None else true[name] @ o.T) for n, o in objects.items()},
                        truth,
                    )["metrics"]
                    for name, objects in alone.items()
                }
                row["better_single"] = max(m["iou_b"] for m in row["views"].values())
                try:
                    estimated, runs_e = compose_views(replace(folder, poses={}), config, tmp, until="physics")
                    row["estimated"] = score({o.name: o for o in estimated.objects}, truth)["metrics"]
                    row["poses"] = {r.view.name: _pose_error(r.pose, true[r.view.name]) for r in runs_e[1:]}
                except Pano3DError as exc:  # a registration refused is a result
                    row["estimated"], row["estimated_error"] = None, str(exc)
        except Exception as exc:
            row = {"status": "failed", "error": _message(exc)}
            out.update(status="failed", error=out["error"] or f"{method.name}: {_message(exc)}")
        row["seconds"] = round(time.perf_counter() - t0, 2)
        out["methods"][method.name] = row
        if log:
            if row["status"] == "ok":
                est = row["estimated"]["iou_b"] if row.get("estimated") else float("nan")
                log(
                    f"{scene.name} {method.name}: IoU-B better single {row['better_single']:.3f}, fused given "
                    f"{row['given']['iou_b']:.3f}, fused estimated {est:.3f} ({row['seconds']:.0f} s)"
                )
            else:
                log(f"{scene.name} {method.name}: FAILED {row['error']}")
    return out


def summarise_views(scenes: list[dict], settings: BenchSettings, views: int) -> dict:
    """Per method: mean IoU-B over the scenes that ran of each view, the better single
    view, fused with given and with estimated poses (estimated: over the scenes it
    registered, also the better single's mean on those), and the counts."""
    methods: dict[str, dict] = {}
    names = list(dict.fromkeys(n for s in scenes for n in s["methods"]))
    for name in names:
        rows = [s["methods"][name] for s in scenes if s["methods"].get(name, {}).get("status") == "ok"]
        est = [r for r in rows if r.get("estimated")]

        def mean(values: list[float]) -> float | None:
            return round(float(np.mean(values)), 4) if values else None

        view_names = list(dict.fromkeys(v for r in rows for v in r["views"]))
        methods[name] = {
            "scenes": len(rows),
            "views": {v: mean([r["views"][v]["iou_b"] for r in rows if v in r["views"]]) for v in view_names},
            "better_single": mean([r["better_single"] for r in rows]),
            "given": mean([r["given"]["iou_b"] for r in rows]),
            "registered": len(est),
            "estimated": mean([r["estimated"]["iou_b"] for r in est]),
            "better_single_registered": mean([r["better_single"] for r in est]),
            "given_at_least_single_plus_0.03": sum(r["given"]["iou_b"] >= r["better_single"] + 0.03 for r in rows),
        }
    return {
        "meta": {
            "views": views,
            "depth": settings.depth,
            "generator": settings.generator,
            "camera_height": settings.camera_height,
            "overrides": list(settings.overrides),
            "scenes": len(scenes),
            "failed_scenes": sum(s["status"] != "ok" for s in scenes),
        },
        "methods": methods,
        "scenes": scenes,
    }


def views_markdown(results: dict) -> str:
    """The fused-against-single IoU-B table of `summarise_views`'s results."""
    meta = results["meta"]
    lines = [
        f"{meta['scenes']} rooms, {meta['views']} views, depth {meta['depth']}, generator {meta['generator']}; "
        "IoU-B (higher is better)",
        "",
        "| method | rooms | " + " | ".join(f"{v} alone" for v in _view_names(results)) + " | better single "
        "| fused, poses given | fused >= single + 0.03 | registered | fused, poses estimated "
        "| better single (registered rooms) |",
        "|---" * (8 + len(_view_names(results))) + "|",
    ]
    for name, m in results["methods"].items():
        cells = [name, str(m["scenes"]), *(_f(m["views"].get(v)) for v in _view_names(results))]
        cells += [_f(m["better_single"]), _f(m["given"]), f"{m['given_at_least_single_plus_0.03']} / {m['scenes']}"]
        cells += [f"{m['registered']} / {m['scenes']}", _f(m["estimated"]), _f(m["better_single_registered"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _view_names(results: dict) -> list[str]:
    return list(dict.fromkeys(v for m in results["methods"].values() for v in m["views"]))


def _f(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"
