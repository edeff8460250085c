"""The align and refine stages' objects and the export's novel view in forked processes
(`Pipeline(processes=N)`, `pano3d compose --processes`): the same placements and files,
bit for bit, as the serial run."""

import os

import numpy as np
import pytest
import torch

from pipeline.cli import main
from pipeline.config import PipelineConfig
from pipeline.errors import Pano3DError
from pipeline.io import load_inputs
from pipeline.runner import Pipeline
from pipeline.scene import ObjectResult, Panorama, SceneInputs
from pipeline.stages.base import PipelineState, StageContext, run_per_object
from pipeline.threads import DEFAULT_MAX_PROCESSES, default_processes, usable_cores


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    out = tmp_path_factory.mktemp("room") / "scene"
    assert main(["synth", "--seed", "11", "--size", "256", "--objects", "4", "--out", str(out)]) == 0
    return out


def test_one_and_two_processes_place_every_object_and_write_every_file_identically(room, tmp_path):
    inputs = load_inputs(str(room))
    states = {
        n: Pipeline(PipelineConfig(), processes=n).run_stages(
            inputs, tmp_path / f"work{n}", out_dir=tmp_path / f"out{n}"
        )[0]
        for n in (1, 2)
    }
    for name in ("scene.ply", "scene.glb", "preview/novel_view.png", "preview/render_panorama.png"):
        assert (tmp_path / "out1" / name).read_bytes() == (tmp_path / "out2" / name).read_bytes(), name
    serial, forked = states[1].objects, states[2].objects
    assert list(serial) == list(forked) and len(serial) >= 3
    for name, a in serial.items():
        b = forked[name]
        assert (a.status, a.error, a.mask_iou) == (b.status, b.error, b.mask_iou)
        assert a.T is not None and np.array_equal(a.T, b.T), name
        assert [(s.stage, s.score) for s in a.history] == [(s.stage, s.score) for s in b.history]
        assert all(np.array_equal(s.T, t.T) for s, t in zip(a.history, b.history, strict=True))


def _context(processes: int) -> StageContext:
    return StageContext("align", PipelineConfig(), None, None, lambda *a, **k: None, lambda: None, processes)


def _state(names: list[str]) -> PipelineState:
    inputs = SceneInputs(Panorama(np.zeros((8, 16, 3), np.uint8)), [])
    state = PipelineState(inputs=inputs)
    state.objects = {n: ObjectResult(n, "chair") for n in names}
    return state


def _fit(obj: ObjectResult) -> None:
    """A per-object step that records the process it ran in and fails one object."""
    if obj.name == "b":
        raise Pano3DError("no crop to align")
    obj.place("align", np.eye(4) * len(obj.name))
    obj.warnings.append(str(os.getpid()))


def test_forked_objects_fail_alone_and_come_back_in_order():
    state = _state(["a", "b", "ccc", "dd"])
    state.objects["dd"].fail("generate", "nothing found")  # already failed: not run again
    run_per_object(_context(2), state, _fit, parallel=True)
    a, b, c, d = state.objects.values()
    assert (a.status, b.status, c.status) == ("placed", "failed", "placed")
    assert b.error == "align: no crop to align" and d.error == "generate: nothing found" and not d.warnings
    assert np.array_equal(c.T, np.eye(4) * 3) and "align" in b.seconds
    assert str(os.getpid()) not in a.warnings + c.warnings  # they ran in forked processes


def test_a_loop_that_is_not_parallel_and_one_process_stay_in_this_process():
    for ctx, parallel in ((_context(2), False), (_context(1), True)):
        state = _state(["a", "ccc"])
        run_per_object(ctx, state, _fit, parallel=parallel)
        assert [o.warnings for o in state.objects.values()] == [[str(os.getpid())]] * 2


def test_default_processes_fill_the_cores_up_to_the_cap():
    assert default_processes(1) == max(1, min(DEFAULT_MAX_PROCESSES, usable_cores()))
    assert default_processes(usable_cores()) == 1
    with pytest.raises(ValueError, match="at least 1"):
        Pipeline(processes=0)
