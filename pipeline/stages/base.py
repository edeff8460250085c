"""The stage API: what a stage backend receives and returns.

A stage backend is a function `(state, ctx) -> StageOutput`: it reads the
`PipelineState` the earlier stages produced and returns the fields of it that it
produced; the runner applies them to the state and checkpoints exactly that dict.
`StageContext` is everything else a backend may use (its config, folders, progress,
cancellation, the selected asset library). `run_per_object` is the per-object loop most
stages are made of: one object's failure fails that object only; the stages whose
objects are independent and expensive (align, refine) let it run the objects in forked
processes (`StageContext.processes`), with the serial run's results.

The stage order is `pipeline.registry.STAGES`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from pipeline.forking import Forked, can_fork
from pipeline.scene import Asset, Background, CropView, ObjectResult, SceneInputs, SceneResult

if TYPE_CHECKING:  # the library (trimesh) and torch load when a stage first asks for them
    import torch

    from pipeline.assets import AssetLibrary

#: A stage's outputs: PipelineState field name -> new value.
StageOutput = dict[str, Any]


@dataclass
class PipelineState:
    """What the stages have produced so far (fields are filled in stage order)."""

    inputs: SceneInputs
    camera_height: float = 1.6
    depth: np.ndarray | None = None  # (H, 2H) ray length metres, NaN unknown
    depth_source: str = "none"
    constraints: dict[str, Any] = field(default_factory=dict)  # per-object depth priors (depth stage)
    crops: dict[str, CropView] = field(default_factory=dict)
    objects: dict[str, ObjectResult] = field(default_factory=dict)
    candidates: dict[str, list[Asset]] = field(default_factory=dict)  # per object, best first (generate stage)
    background: Background = field(default_factory=Background)
    result: SceneResult | None = None
    outputs: dict[str, str] = field(default_factory=dict)


class Report(Protocol):
    """Progress inside a stage: `fraction` of the stage done in [0, 1], what it is doing,
    and which unit (object) of how many when it works unit by unit."""

    def __call__(
        self, fraction: float, message: str = "", index: int | None = None, total: int | None = None
    ) -> None: ...


@dataclass
class StageContext:
    """What a stage backend may use besides the state."""

    stage: str
    config: PipelineConfig
    workdir: Path
    out_dir: Path | None
    report: Report
    check_cancel: Callable[[], None]
    #: Processes the parallel per-object loops may use (`pipeline.threads.default_processes`;
    #: 1: every object in this process).
    processes: int = 1

    @property
    def library(self) -> AssetLibrary:
        """The asset library the config selects (`generate.library`; the shipped one by
        default): the generator's candidates and the size and placement priors of labels
        all come from it."""
        from pipeline.assets import library_for

        return library_for(self.config.generate.library)

    @property
    def device(self) -> torch.device:
        """The torch device of the config's `device` setting (`pipeline.device`): every
        tensor a stage makes is created there."""
        from pipeline.device import resolve_device

        return resolve_device(self.config.device)

    def objects(
        self, state: PipelineState, only_placeable: bool = True, span: tuple[float, float] = (0.0, 1.0)
    ) -> Iterator[tuple[int, int, ObjectResult]]:
        """Iterate (index, total, ObjectResult) with progress and cancellation checks;
        span: the part of the stage's progress the loop covers (a stage of two passes)."""
        items = [o for o in state.objects.values() if not only_placeable or o.status != "failed"]
        lo, hi = span
        for k, obj in enumerate(items):
            self.check_cancel()
            self.report(lo + (hi - lo) * k / max(len(items), 1), obj.name, k, len(items))
            yield k, len(items), obj


StageFunction = Callable[[PipelineState, StageContext], StageOutput]


def run_per_object(
    ctx: StageContext,
    state: PipelineState,
    fn: Callable[[ObjectResult], None],
    span: tuple[float, float] = (0.0, 1.0),
    *,
    parallel: bool = False,
) -> None:
    """Apply fn to every not-yet-failed object; an exception fails that object only.
    span: as in StageContext.objects. parallel: fn reads nothing another object's fn
    writes, so the objects may run in up to `ctx.processes` forked processes
    (`pipeline.forking`), each sending its object back; the results are those of the
    serial loop, object by object."""
    pending = [o for o in state.objects.values() if o.status != "failed"]
    processes = min(ctx.processes, len(pending)) if parallel else 1
    if processes <= 1 or not can_fork(ctx.device.type):
        for _, _, obj in ctx.objects(state, span=span):
            _run_one(ctx.stage, fn, obj)
        return

    def forked(index: int) -> dict[str, Any]:
        """In a forked process: fn on object `index`; its fields back, less its asset
        unless fn replaced it (the parent holds the same one)."""
        obj = pending[index]
        asset = obj.asset
        _run_one(ctx.stage, fn, obj)
        return {f.name: getattr(obj, f.name) for f in fields(obj) if f.name != "asset" or obj.asset is not asset}

    with Forked(forked, len(pending), processes) as pool:  # on cancel: only the objects in flight finish
        for (_, _, obj), changed in zip(ctx.objects(state, span=span), pool.results(), strict=True):
            for name, value in changed.items():
                setattr(obj, name, value)


def _run_one(stage: str, fn: Callable[[ObjectResult], None], obj: ObjectResult) -> None:
    t = time.perf_counter()
    try:
        fn(obj)
    except Pano3DError as exc:
        obj.fail(stage, str(exc))
    except Exception as exc:  # per-object isolation: one bad object never aborts the scene
        obj.fail(stage, f"{type(exc).__name__}: {exc}")
    obj.seconds[stage] = round(obj.seconds.get(stage, 0.0) + time.perf_counter() - t, 4)
