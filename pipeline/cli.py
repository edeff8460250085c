"""The ``pano3d`` command line. Subcommands live in ``pipeline.commands`` modules."""

from __future__ import annotations

import argparse
import platform
import sys

from pipeline import __version__
from pipeline.errors import Pano3DError


def _cmd_info(args: argparse.Namespace) -> int:
    from pipeline import registry

    print(f"Pano3DComposer {__version__}  (Python {platform.python_version()}, {platform.machine()})")
    print(_runtime_line())
    print()
    print("Backends per stage ([x] can run here, [ ] cannot, with the reason):")
    by_stage: dict[str, list] = {}
    for b in registry.backends():
        by_stage.setdefault(b.stage, []).append(b)
    for stage in registry.STAGES:
        items = by_stage.get(stage, [])
        print(f"  {stage}")
        if not items:
            print("      (no backend yet)")
        for b in items:
            av = b.available()
            mark = "x" if av.ok else " "
            reason = f"  -- {av.reason}" if av.reason else ""
            print(f"    [{mark}] {b.name:<20} {b.description}{reason}")
    print()
    print(learned_summary())
    return 0


def learned_summary() -> str:
    """Which learned backends and backend options are ready here (`pipeline.registry.
    learned_readiness`, `option_readiness`: files and packages checked, no model loaded)."""
    from pipeline import registry

    lines = [
        f"Learned backends (packages importable and weights under {registry.models_dir()} present; "
        "files checked, nothing loaded: `pano3d models` loads them):"
    ]
    named = [(f"{b.stage}.backend={b.name}", av) for b, av in registry.learned_readiness()]
    for name, av in named + registry.option_readiness():
        lines.append(f"  {name:<32} " + ("ready" if av.ok else f"not ready: {av.reason}"))
    return "\n".join(lines)


def _runtime_line() -> str:
    parts = []
    try:
        import torch

        dev = "CUDA " + torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CPU only"
        parts.append(f"torch {torch.__version__} ({dev}, {torch.get_num_threads()} threads)")
    except Exception as exc:  # info must report, not crash, on a half-installed machine
        parts.append(f"torch unavailable ({exc})")
    try:
        import cv2

        parts.append(f"OpenCV {cv2.__version__}")
    except Exception as exc:
        parts.append(f"OpenCV unavailable ({exc})")
    return "Runtime: " + ", ".join(parts)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pano3d",
        description="Pano3DComposer: a 360-degree panorama in, an editable metric 3D scene out.",
    )
    parser.add_argument("--version", action="version", version=f"pano3d {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("info", help="list the backends of every stage and whether each can run here")
    p.set_defaults(func=_cmd_info)
    for register in _subcommand_registrars():
        register(sub)
    return parser


def _subcommand_registrars():
    """The library's command modules (each exposes ``add_parser(subparsers)``), in help
    order, then the ``add_parser`` functions of the entry-point group ``pano3d.commands``:
    the service's commands come from there, so the library never imports the web package."""
    import importlib
    import importlib.metadata

    for name in COMMAND_MODULES:
        yield importlib.import_module(name).add_parser
    for entry in sorted(importlib.metadata.entry_points(group=COMMAND_ENTRY_POINTS), key=lambda e: e.name):
        yield entry.load()


#: The library's modules that add subcommands (kept light at import time).
COMMAND_MODULES: tuple[str, ...] = (
    "pipeline.commands.compose",
    "pipeline.commands.synth",
    "pipeline.commands.bench",
    "pipeline.commands.models",
    "pipeline.commands.cache",
)
#: Entry-point group of ``add_parser(subparsers)`` functions of other packages.
COMMAND_ENTRY_POINTS = "pano3d.commands"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Pano3DError as exc:
        print(f"pano3d: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
