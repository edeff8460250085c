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

Numeric arrays of at least `_PACK_BYTES` are stored losslessly compressed (their byte
planes, zlib level 1 where a sample compresses: `_pack_array`); a stage's crops are mostly white and mask,
background Gaussians share exponents and high bytes, so the 8-object room's
checkpoints are less than half the pickled arrays' size, for a fraction of a second.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import time
import zlib
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from pipeline import __version__, registry
from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from pipeline.progress import ProgressCallback, ProgressTracker
from pipeline.registry import STAGES
from pipeline.scene import Asset, ObjectResult, SceneInputs, SceneResult
from pipeline.stages.base import PipelineState, StageContext, StageOutput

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
CHECKPOINT_VERSION = 2


class Cancelled(Exception):
    """The run was cancelled between stages or objects."""


class StageFailed(Pano3DError):
    """A whole stage failed (not a single object); the message names the stage."""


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
    """Runs the stages with the backends named in `config`; `processes`: how many
    processes the per-object stages that can (align, refine) may fork to (1: none; the
    results do not depend on it, so it is not part of any fingerprint)."""

    def __init__(self, config: PipelineConfig | None = None, processes: int = 1):
        if processes < 1:
            raise ValueError(f"processes must be at least 1, got {processes}")
        self.config = config or PipelineConfig()
        self.processes = processes

    def backend_name(self, stage: str) -> str:
        if stage in _FIXED_BACKEND:
            return _FIXED_BACKEND[stage]
        return getattr(self.config, stage).backend

    def check_backends(self) -> None:
        """Fail early, before any work, when a configured backend is unknown or cannot run
        here, or the `device` setting names a CUDA device this machine does not have."""
        from pipeline.device import resolve_device  # imports torch: not at the runner's import

        resolve_device(self.config.device)
        for stage in STAGES:
            name = self.backend_name(stage)
            try:
                b = registry.get(stage, name)
            except KeyError as exc:
                raise Pano3DError(str(exc.args[0]) + f" (set it with --set {stage}.backend=NAME)") from None
            av = b.available()
            if av.ok:
                av = b.options_available(getattr(self.config, stage, None))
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
        if until is not None and until not in STAGES:
            raise Pano3DError(f"unknown stage {until!r}; stages are {', '.join(STAGES)}")
        stages = STAGES if until is None else STAGES[: STAGES.index(until) + 1]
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
            section: dict[str, Any] = {
                "stage": stage,
                "backend": name,
                "config": self.config.section(stage),
                "out": str(out) if stage == "export" else None,
            }
            # Only where given (a multi-view run), so a single view's fingerprints stay as they were.
            if stage == "generate" and inputs.generate_only is not None:
                section["generate_only"] = sorted(inputs.generate_only)
            if stage == "align" and inputs.given_assets:
                section["given_assets"] = _digest_assets(inputs.given_assets)
                _give_assets(state, inputs.given_assets)
            spec = json.dumps(section, sort_keys=True, default=str)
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
                partial(tracker.emit, stage, "progress"),
                check_cancel,
                self.processes,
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


def _digest_assets(given: dict[str, list[Asset]]) -> str:
    """What identifies given candidates: each one's source, score, hints and mesh."""
    h = hashlib.sha256()
    for name in sorted(given):
        for a in given[name]:
            h.update(repr((name, a.source, a.score, sorted(a.hints.items(), key=str))).encode())
            if a.mesh is not None:
                h.update(np.ascontiguousarray(a.mesh.vertices).tobytes())
                h.update(np.ascontiguousarray(a.mesh.faces).tobytes())
    return h.hexdigest()


def _give_assets(state: PipelineState, given: dict[str, list[Asset]]) -> None:
    """Another view's candidates for the objects this run's generate stage did not make
    (`SceneInputs.given_assets`), before the align stage, as if the generate stage had."""
    for name, found in given.items():
        obj = state.objects.get(name)
        if obj is not None and obj.status != "failed" and obj.asset is None and found:
            obj.asset = found[0]
            state.candidates[name] = list(found)


def _apply(state: PipelineState, delta: StageOutput) -> None:
    for key, value in delta.items():
        if not hasattr(state, key):
            raise AttributeError(f"stage output {key!r} is not a PipelineState field")
        setattr(state, key, value)


def _earlier_outputs(state: PipelineState, delta: StageOutput) -> dict[int, str]:
    """{id(value): field} of the state's fields that this stage did not return (so did
    not change): what its checkpoint stores as references."""
    return {
        id(value): name
        for name in state.__dataclass_fields__
        if name not in delta and not isinstance(value := getattr(state, name), str | int | float | type(None))
    }


#: Arrays at least this large (bytes) are compressed in checkpoints; smaller ones are
#: not worth a zlib call.
_PACK_BYTES = 1 << 16


#: A byte plane is stored as it is when zlib makes its sample (SAMPLES chunks of
#: SAMPLE_BYTES spread over it) no smaller than this share: a float's low mantissa
#: bytes are noise, which zlib takes as long over as over the rest, to save nothing.
_SAMPLES, _SAMPLE_BYTES, _INCOMPRESSIBLE = 4, 4096, 0.9


def _pack_plane(plane: bytes) -> tuple[bool, bytes]:
    """(compressed, data) of one byte plane: zlib level 1 unless its sample says noise."""
    step = max(len(plane) // _SAMPLES, _SAMPLE_BYTES)
    sample = b"".join(plane[i : i + _SAMPLE_BYTES] for i in range(0, len(plane), step))
    if len(zlib.compress(sample, 1)) >= _INCOMPRESSIBLE * len(sample):
        return False, plane
    return True, zlib.compress(plane, 1)


def _pack_array(a: np.ndarray) -> tuple[str, tuple[int, ...], list[tuple[bool, bytes]]]:
    """(dtype, shape, packed byte planes) of a numeric array: byte k of every element
    together (a float's exponent bytes repeat, its low bytes do not), the shuffle that
    makes zlib worth it on floats; each plane `_pack_plane`d."""
    a = np.ascontiguousarray(a)
    planes = a.reshape(-1).view(np.uint8).reshape(-1, a.itemsize).T
    return a.dtype.str, a.shape, [_pack_plane(p.tobytes()) for p in planes]


def _unpack_array(dtype: str, shape: tuple[int, ...], planes: list[tuple[bool, bytes]]) -> np.ndarray:
    """The array `_pack_array` stored, bit for bit (C order, writeable)."""
    stacked = np.stack([np.frombuffer(zlib.decompress(d) if packed else d, np.uint8) for packed, d in planes])
    return np.array(stacked.T, order="C").view(dtype).reshape(shape)  # a copy: frombuffer's is read-only


class _Pickler(pickle.Pickler):
    def __init__(self, file: BinaryIO, earlier: dict[int, str]) -> None:
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.earlier = earlier

    def persistent_id(self, obj: object) -> str | None:
        return self.earlier.get(id(obj))

    def reducer_override(self, obj: object) -> Any:
        # Called after the memo: an array referenced twice is still stored once.
        if type(obj) is np.ndarray and obj.dtype.kind in "biufc" and obj.nbytes >= _PACK_BYTES:
            return _unpack_array, _pack_array(obj)
        return NotImplemented


class _Unpickler(pickle.Unpickler):
    def __init__(self, file: BinaryIO, state: PipelineState) -> None:
        super().__init__(file)
        self.state = state

    def persistent_load(self, pid: Any) -> Any:
        if pid not in self.state.__dataclass_fields__:
            raise pickle.UnpicklingError(f"checkpoint refers to an unknown state field {pid!r}")
        return getattr(self.state, pid)


def _save(stage_dir: Path, fingerprint: str, delta: StageOutput, seconds: float, earlier: dict[int, str]) -> None:
    stage_dir.mkdir(parents=True, exist_ok=True)
    tmp = stage_dir / "output.pkl.tmp"
    with open(tmp, "wb") as f:
        _Pickler(f, earlier).dump(delta)
    os.replace(tmp, stage_dir / "output.pkl")  # atomic: a kill never leaves half a checkpoint
    (stage_dir / "fingerprint.json").write_text(
        json.dumps({"fingerprint": fingerprint, "seconds": seconds, "version": CHECKPOINT_VERSION})
    )


def _restore(stage_dir: Path, fingerprint: str, state: PipelineState) -> tuple[StageOutput, float] | None:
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
