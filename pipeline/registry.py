"""Backends chosen by name, per stage.

Every stage of the pipeline has one or more backends. A backend registers itself
with a name, a one-line description and an availability probe (can it run on this
machine: are its packages importable, its weights present, a GPU there?). The
pipeline picks backends by the names in its config; ``pano3d info`` prints this
table. Backend factories are imported lazily so nothing heavy loads unless selected.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass, field
from typing import Callable

#: Stage order of the pipeline (paper section 3.1, plus the product's extra stages).
STAGES: tuple[str, ...] = (
    "segment",
    "depth",
    "crops",
    "generate",
    "align",
    "refine",
    "physics",
    "background",
    "compose",
    "export",
    "render",
)


@dataclass(frozen=True)
class Availability:
    ok: bool
    reason: str = ""


@dataclass(frozen=True)
class Backend:
    stage: str
    name: str
    description: str
    factory: str  # "module:attribute", imported only when the backend is built
    probe: Callable[[], Availability] = field(default=lambda: Availability(True))

    def available(self) -> Availability:
        try:
            return self.probe()
        except Exception as exc:  # a broken probe means "cannot run", never a crash
            return Availability(False, f"probe failed: {exc}")

    def load(self):
        module_name, _, attr = self.factory.partition(":")
        return getattr(importlib.import_module(module_name), attr)


_REGISTRY: dict[tuple[str, str], Backend] = {}


def register(backend: Backend) -> Backend:
    if backend.stage not in STAGES:
        raise ValueError(f"unknown stage {backend.stage!r}; stages are {', '.join(STAGES)}")
    _REGISTRY[(backend.stage, backend.name)] = backend
    return backend


def backends(stage: str | None = None) -> list[Backend]:
    _load_builtin()
    items = [b for (s, _), b in _REGISTRY.items() if stage is None or s == stage]
    return sorted(items, key=lambda b: (STAGES.index(b.stage), b.name))


def get(stage: str, name: str) -> Backend:
    _load_builtin()
    try:
        return _REGISTRY[(stage, name)]
    except KeyError:
        known = ", ".join(b.name for b in backends(stage)) or "none"
        raise KeyError(f"no backend {name!r} for stage {stage!r}; available: {known}") from None


def requires_modules(*modules: str) -> Callable[[], Availability]:
    """Probe that checks the given modules can be imported, without importing them."""

    def probe() -> Availability:
        missing = [m for m in modules if importlib.util.find_spec(m) is None]
        if missing:
            return Availability(False, "missing Python package(s): " + ", ".join(missing))
        return Availability(True)

    return probe


def requires_cuda() -> Availability:
    if importlib.util.find_spec("torch") is None:
        return Availability(False, "torch is not installed")
    import torch

    if not torch.cuda.is_available():
        return Availability(False, "no CUDA device")
    return Availability(True, torch.cuda.get_device_name(0))


_BUILTIN_MODULES = ("pipeline.backends",)
_loaded = False


def _load_builtin() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for name in _BUILTIN_MODULES:
        importlib.import_module(name)
