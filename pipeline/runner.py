"""The stage runner: `Pipeline(config).run(inputs, workdir, progress)`.

Stages run in order (segment -> depth -> crops -> generate -> align -> refine ->
physics -> background -> compose -> export), each with the backend its config names.
After each stage its outputs are written to `workdir/<stage>/` with a fingerprint of
everything that determined them (inputs, upstream fingerprints, the stage's config
and backend); a rerun with the same workdir restores finished stages whose
fingerprint still matches and runs the rest. That is what lets a killed worker resume.

Checkpoints are Python pickles: a workdir is the pipeline's private scratch space and
must not be shared with untrusted parties. A stage's checkpoint holds what the stage
returned, with every earlier stage's output it refers to (the compose and export
stages' SceneResult holds the background) stored as a reference to that stage's
checkpoint, restored as the same object: each array is stored once. That relies on
the rule every stage follows: it returns each state field it changes.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline import __version__, registry
from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from pipeline.progress import ProgressCallback, ProgressTracker
from pipeline.scene import Asset, Background, CropView, ObjectResult, SceneInputs, SceneResult

#: Stage order: the registry's, the one place it is written.
STAGE_ORDER = registry.STAGES
#: The share of a typical run's time each stage takes (for progress).
STAGE_WEIGHTS: dict[str, float] = {
    "segment": 2,
    "depth": 3,
    "crops": 5,
    "generate": 15,
    "align": 35,
    "refine": 15,
    "physics": 2,
    "background": 10,
    "compose": 1,
    "export": 12,
}
#: Stages whose backend is fixed (not chosen by config).
_FIXED_BACKEND = {"crops": "perspective", "compose": "default", "export": "files"}
#: Bumped when a checkpoint's content changes meaning.
CHECKPOINT_VERSION = 1


class Cancelled(Exception):
    """The run was cancelled between stages or objects."""


class StageFailed(Pano3DError):
    """A whole stage failed (not a single object); the message names the stage."""


@dataclass
class PipelineState:
    """What the stages have produced so far (fields are filled in stage order)."""

    inputs: SceneInputs
    camera_height: float = 1.6
    depth: np.ndarray | None = None  # (H, 2H) ray length metres, NaN unknown
    depth_source: str = "none"
    constraints: dict = field(default_factory=dict)  # per-object depth priors (depth stage)
    crops: dict[str, CropView] = field(default_factory=dict)
    objects: dict[str, ObjectResult] = field(default_factory=dict)
    candidates: dict[str, list[Asset]] = field(default_factory=dict)  # per object, best first (generate stage)
    background: Background = field(default_factory=Background)
    result: SceneResult | None = None
    outputs: dict[str, str] = field(default_factory=dict)


@dataclass
class StageContext:
    """What a stage backend may use besides the state."""

    stage: str
    config: PipelineConfig
    workdir: Path
    out_dir: Path | None
    report: Callable[[float, str, int | None, int | None], None]
    check_cancel: Callable[[], None]

    def objects(self, state: PipelineState, only_placeable: bool = True, span: tuple[float, float] = (0.0, 1.0)):
        """Iterate (index, total, ObjectResult) with progress and cancellation checks;
        span: the part of the stage's progress the loop covers (a stage of two passes)."""
        items = [o for o in state.objects.values() if not only_placeable or o.status != "failed"]
        lo, hi = span
        for k, obj in enumerate(items):
            self.check_cancel()
            self.report(lo + (hi - lo) * k / max(len(items), 1), obj.name, k, len(items))
            yield k, len(items), obj


def run_per_object(
    ctx: StageContext, state: PipelineState, fn: Callable[[ObjectResult], None], span: tuple[float, float] = (0.0, 1.0)
) -> None:
    """Apply fn to every not-yet-failed object; an exception fails that object only.
    span: as in StageContext.objects."""
    for _, _, obj in ctx.objects(state, span=span):
        t = time.perf_counter()
        try:
            fn(obj)
        except Pano3DError as exc:
            obj.fail(ctx.stage, str(exc))
        except Exception as exc:  # per-object isolation: one bad object never aborts the scene
            obj.fail(ctx.stage, f"{type(exc).__name__}: {exc}")
        obj.seconds[ctx.stage] = round(obj.seconds.get(ctx.stage, 0.0) + time.perf_counter() - t, 4)


def _digest_inputs(inputs: SceneInputs) -> str:
    h = hashlib.sha256()
    p = inputs.panorama
    h.update(np.ascontiguousarray(p.rgb).tobytes())
    if p.depth is not None:
        h.update(np.ascontiguousarray(p.depth).tobytes())
    for inst in inputs.instances:
        h.update(inst.name.encode() + b"\0" + inst.label.encode() + b"\0")
        if inst.mask is not None:
            h.update(np.packbits(np.asarray(inst.mask, bool)).tobytes())
        h.update(repr(inst.box).encode())
    h.update(repr((inputs.camera_height, sorted(inputs.assets.items()))).encode())
    return h.hexdigest()


class Pipeline:
    """Runs the stages with the backends named in `config`."""

    def __init__(self, config: PipelineConfig | None = None):
        self.config = config or PipelineConfig()

    def backend_name(self, stage: str) -> str:
        if stage in _FIXED_BACKEND:
            return _FIXED_BACKEND[stage]
        return getattr(self.config, stage).backend

    def check_backends(self) -> None:
        """Fail early, before any work, when a configured backend is unknown or cannot run here."""
        for stage in STAGE_ORDER:
            name = self.backend_name(stage)
            try:
                b = registry.get(stage, name)
            except KeyError as exc:
                raise Pano3DError(str(exc.args[0]) + f" (set it with --set {stage}.backend=NAME)") from None
            av = b.available()
            if not av.ok:
                raise Pano3DError(f"backend {name!r} of stage {stage!r} cannot run here: {av.reason}")

    def run(
        self,
        inputs: SceneInputs,
        workdir: str | Path,
        progress: ProgressCallback | None = None,
        out_dir: str | Path | None = None,
        cancel: Callable[[], bool] | None = None,
    ) -> SceneResult:
        """Run every stage; returns the SceneResult (with `outputs` when exported).

        workdir: checkpoint folder (created); reuse it to resume. out_dir: where the
        export stage writes the deliverables (default workdir/out). cancel: polled
        between stages and objects; when it returns True the run raises Cancelled.
        """
        state, seconds = self.run_stages(inputs, workdir, progress, out_dir, cancel)
        result = state.result
        if result is None:
            raise StageFailed("the compose stage produced no result")
        result.seconds = seconds
        result.outputs = dict(state.outputs)
        return result

    def run_stages(
        self,
        inputs: SceneInputs,
        workdir: str | Path,
        progress: ProgressCallback | None = None,
        out_dir: str | Path | None = None,
        cancel: Callable[[], bool] | None = None,
        until: str | None = None,
    ) -> tuple[PipelineState, dict[str, float]]:
        """Run the stages in order up to and including `until` (default: all); returns
        the state and the wall seconds per stage (a restored stage reports the seconds
        it took when it ran). Arguments as `run`. Runs that share a workdir and differ
        only in later stages reuse the earlier stages' checkpoints (the benchmark runs
        every method this way)."""
        if until is not None and until not in STAGE_ORDER:
            raise Pano3DError(f"unknown stage {until!r}; stages are {', '.join(STAGE_ORDER)}")
        stages = STAGE_ORDER if until is None else STAGE_ORDER[: STAGE_ORDER.index(until) + 1]
        self.check_backends()
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        out = Path(out_dir) if out_dir is not None else workdir / "out"
        tracker = ProgressTracker(STAGE_WEIGHTS, progress)
        # Level the panorama before any stage (the fingerprint stays the raw inputs').
        # Imported here: OpenCV is a stage dependency, not the runner's.
        from pipeline.geometry.upright import upright_inputs

        state = PipelineState(inputs=upright_inputs(inputs, self.config.inputs.upright))
        state.camera_height = float(
            self.config.camera_height or inputs.camera_height or self.config.default_camera_height
        )
        state.objects = {i.name: ObjectResult(i.name, i.label) for i in inputs.instances}
        # The package version is part of every fingerprint: a new release never trusts
        # checkpoints an older one wrote.
        fingerprint = hashlib.sha256(
            f"v{CHECKPOINT_VERSION}:{__version__}:{_digest_inputs(inputs)}:upright={self.config.inputs.upright}".encode()
        ).hexdigest()
        seconds: dict[str, float] = {}

        def check_cancel() -> None:
            if cancel is not None and cancel():
                raise Cancelled("the run was cancelled")

        for stage in stages:
            check_cancel()
            name = self.backend_name(stage)
            spec = json.dumps(
                {
                    "stage": stage,
                    "backend": name,
                    "config": self.config.section(stage),
                    "out": str(out) if stage == "export" else None,
                },
                sort_keys=True,
                default=str,
            )
            fingerprint = hashlib.sha256((fingerprint + spec).encode()).hexdigest()
            stage_dir = workdir / stage
            restored = _restore(stage_dir, fingerprint, state)
            if restored is not None:
                delta, secs = restored
                _apply(state, delta)
                seconds[stage] = secs
                tracker.emit(stage, "skipped", 1.0, "restored from checkpoint")
                continue
            tracker.emit(stage, "started", 0.0, name)
            ctx = StageContext(
                stage,
                self.config,
                workdir,
                out,
                lambda f, msg="", i=None, n=None, _s=stage: tracker.emit(_s, "progress", f, msg, i, n),
                check_cancel,
            )
            t0 = time.perf_counter()
            try:
                delta = registry.get(stage, name).load()(state, ctx) or {}
            except (Cancelled, KeyboardInterrupt):
                tracker.emit(stage, "failed", 0.0, "interrupted")
                raise
            except Pano3DError as exc:
                tracker.emit(stage, "failed", 0.0, str(exc))
                raise StageFailed(f"{stage} ({name}): {exc}") from exc
            except Exception as exc:
                tracker.emit(stage, "failed", 0.0, f"{type(exc).__name__}: {exc}")
                raise StageFailed(f"{stage} ({name}) failed: {type(exc).__name__}: {exc}") from exc
            seconds[stage] = round(time.perf_counter() - t0, 4)
            earlier = _earlier_outputs(state, delta)
            _apply(state, delta)
            _save(stage_dir, fingerprint, delta, seconds[stage], earlier)
            tracker.emit(stage, "finished", 1.0, f"{seconds[stage]:.2f} s")
        return state, seconds


def _apply(state: PipelineState, delta: dict) -> None:
    for key, value in delta.items():
        if not hasattr(state, key):
            raise AttributeError(f"stage output {key!r} is not a PipelineState field")
        setattr(state, key, value)


def _earlier_outputs(state: PipelineState, delta: dict) -> dict[int, str]:
    """{id(value): field} of the state's fields that this stage did not return (so did
    not change): what its checkpoint stores as references."""
    return {
        id(value): name
        for name in state.__dataclass_fields__
        if name not in delta and not isinstance(value := getattr(state, name), str | int | float | type(None))
    }


class _Pickler(pickle.Pickler):
    def __init__(self, file, earlier: dict[int, str]):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.earlier = earlier

    def persistent_id(self, obj):
        return self.earlier.get(id(obj))


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, state: PipelineState):
        super().__init__(file)
        self.state = state

    def persistent_load(self, pid):
        if pid not in self.state.__dataclass_fields__:
            raise pickle.UnpicklingError(f"checkpoint refers to an unknown state field {pid!r}")
        return getattr(self.state, pid)


def _save(stage_dir: Path, fingerprint: str, delta: dict, seconds: float, earlier: dict[int, str]) -> None:
    stage_dir.mkdir(parents=True, exist_ok=True)
    tmp = stage_dir / "output.pkl.tmp"
    with open(tmp, "wb") as f:
        _Pickler(f, earlier).dump(delta)
    os.replace(tmp, stage_dir / "output.pkl")  # atomic: a kill never leaves half a checkpoint
    (stage_dir / "fingerprint.json").write_text(
        json.dumps({"fingerprint": fingerprint, "seconds": seconds, "version": CHECKPOINT_VERSION})
    )


def _restore(stage_dir: Path, fingerprint: str, state: PipelineState) -> tuple[dict, float] | None:
    """The stage's checkpoint when its fingerprint matches; its references resolve to
    the state's fields, which the earlier stages (restored or run) have just set."""
    try:
        meta = json.loads((stage_dir / "fingerprint.json").read_text())
        if meta.get("fingerprint") != fingerprint:
            return None
        with open(stage_dir / "output.pkl", "rb") as f:
            return _Unpickler(f, state).load(), float(meta.get("seconds", 0.0))
    except (OSError, ValueError, pickle.UnpicklingError, EOFError, AttributeError):
        return None
