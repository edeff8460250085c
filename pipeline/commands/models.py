"""``pano3d models``: every backend (or backend option) that loads weights, where it expects them, whether
they are there and load, their licence, and the command that fetches them."""

from __future__ import annotations

import argparse
import json

from pipeline.errors import Pano3DError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "models",
        help="list the learned backends' weights: expected folder, present and loading, licence, fetch command",
        description="List every backend that loads weights (from the registry), the folder it expects under "
        "$PANO3D_MODELS_DIR, whether it is there and loads, its licence and the command that fetches it on a "
        "machine with internet. Nothing is downloaded.",
    )
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    p.add_argument("--no-load", action="store_true", help="only check that the folders exist (no model is loaded)")
    p.set_defaults(func=_cmd_models)


def model_rows(load: bool = True) -> list[dict]:
    """One row per (backend, weights) of every registered backend (or backend option,
    optional weights, or text backend) that declares weights."""
    from pipeline import registry
    from pipeline.backends import TEXT_WEIGHTS

    # (stage, backend, device, weights): the stages' backends, then text-to-scene's (not a stage).
    listed = [
        (b.stage, name, b.device, w)
        for b in registry.backends()
        for name, w in [(b.name, w) for w in b.weights]
        + [(f"{b.name} {o}", w) for o, w in b.option_weights]
        + [(f"{b.name} (optional)", w) for w in b.optional_weights]
    ] + [("text", name, "any", w) for name, w in TEXT_WEIGHTS]
    rows = []
    for stage, name, dev, w in listed:
        path = registry.weight_path(w)
        card = w if isinstance(w, registry.ModelWeights) else None
        checked = load and card is not None and bool(card.check)
        if not path.exists():
            status = registry.Availability(False, "missing")
        elif card is not None and checked:
            status = card.loads(path)
        elif card is not None:
            # No loader of ours to try (a package's own pipeline, e.g. TRELLIS): the files only.
            status = card.present(path)
        else:
            status = registry.Availability(True, "present")
        rows.append(
            {
                "stage": stage,
                "backend": name,
                "device": dev,
                "folder": str(path),
                "ok": status.ok,
                "status": (
                    ("loads" if checked else "present (files only: its package loads it when a job runs)")
                    if status.ok
                    else status.reason
                ),
                "source": card.source if card else None,
                "licence": card.licence if card else None,
                "fetch": card.fetch_command() if card else None,
            }
        )
    return rows


def _cmd_models(args: argparse.Namespace) -> int:
    from pipeline.registry import MODELS_DIR_ENV, models_dir

    rows = model_rows(load=not args.no_load)
    if args.json:
        print(json.dumps({"models_dir": str(models_dir()), "models": rows}, indent=2))
        return 0
    print(f"Models folder: {models_dir()}  (set {MODELS_DIR_ENV} to change it; nothing is downloaded)")
    if not rows:
        raise Pano3DError("no registered backend declares weights")
    for r in rows:
        mark = "x" if r["ok"] else " "
        print(f"\n[{mark}] {r['stage']}.backend={r['backend']}  (device {r['device']})")
        print(f"    folder   {r['folder']}  -- {r['status']}")
        if r["source"]:
            print(f"    model    {r['source']}, licence {r['licence']}")
            print(f"    fetch    {r['fetch']}")
        else:
            print("    model    trained here (see the backend's docs); no public download")
    return 0
