"""The `device` setting (issue 19): validation, the clear error when CUDA is asked for and
absent (before any stage runs), identical results for `cpu` and `auto` on a CPU-only
machine, the gpu queue, and (where a GPU is present) the torch paths on CUDA."""

import numpy as np
import pytest
import torch
import trimesh
from align_helpers import placed_on_floor, render_inputs, run_stages

from pipeline.config import PipelineConfig, config_from_dict, load_config
from pipeline.device import resolve_device
from pipeline.errors import Pano3DError
from pipeline.geometry.camera import PinholeCamera
from pipeline.render.soft import SoftPose, soft_render, soft_samples
from pipeline.runner import Pipeline
from worker.queue import CPU_QUEUE, GPU_QUEUE, queue_for

NO_CUDA = not torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(NO_CUDA, reason="no CUDA device on this machine (run on a GPU worker)")
STAGES = {"depth": "given", "crops": "perspective", "align": "render-compare", "refine": "render-compare-step"}


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_the_setting_takes_auto_cpu_cuda_and_cuda_n_and_nothing_else():
    assert PipelineConfig().device == "auto"
    for ok in ("auto", "cpu", "cuda", "cuda:1"):
        assert config_from_dict({"device": ok}).device == ok
    for bad in ("gpu", "cuda:", "cuda:x", "CPU", "mps"):
        with pytest.raises(Pano3DError, match="device"):
            config_from_dict({"device": bad})


def test_auto_and_cpu_are_the_cpu_here_and_cuda_cuda_n_fail_with_the_reason():
    if not NO_CUDA:
        pytest.skip("this machine has CUDA; the error is for machines without it")
    assert resolve_device("auto") == resolve_device("cpu") == torch.device("cpu")
    for setting in ("cuda", "cuda:0", "cuda:3"):
        with pytest.raises(Pano3DError, match=rf"device={setting} but torch sees no CUDA device.*device=cpu"):
            resolve_device(setting)


def test_cuda_without_cuda_fails_before_any_stage_runs(tmp_path):
    if not NO_CUDA:
        pytest.skip("this machine has CUDA; the error is for machines without it")
    inputs = render_inputs([("object_0", "chair", placed_on_floor("chair", 30.0, 2.2, 20.0))], height=64)
    events = []
    with pytest.raises(Pano3DError, match="no CUDA device"):
        Pipeline(load_config(overrides=["device=cuda"])).run(inputs, tmp_path / "work", progress=events.append)
    assert events == []  # no stage started
    assert not (tmp_path / "work").exists()  # nor was a checkpoint folder made


def test_cpu_and_auto_give_identical_placements(tmp_path):
    """Render-compare and its refinement (soft renderer, targets, Adam) with device=cpu,
    device=auto and the default config: the same T to the last bit."""
    T = placed_on_floor("chair", 30.0, 2.2, 20.0)
    inputs = render_inputs([("object_0", "chair", T)], height=128)
    results = []
    for overrides in ([], ["device=cpu"], ["device=auto"]):
        config = load_config(overrides=overrides)
        state = run_stages(inputs, config, STAGES, tmp_path, assets={"object_0": "chair"})
        obj = state.objects["object_0"]
        assert obj.status == "placed", obj.error
        results.append((obj.T, [h for h in obj.history]))
    (T0, h0), *rest = results
    for T1, h1 in rest:
        np.testing.assert_array_equal(T1, T0)
        assert len(h1) == len(h0)


def test_jobs_that_ask_for_cuda_go_to_the_gpu_queue():
    assert queue_for(PipelineConfig()) == CPU_QUEUE
    assert queue_for(config_from_dict({"device": "cpu"})) == CPU_QUEUE
    assert queue_for(config_from_dict({"device": "cuda"})) == GPU_QUEUE
    assert queue_for(config_from_dict({"device": "cuda:1"})) == GPU_QUEUE


@needs_cuda
def test_soft_render_on_cuda_matches_the_cpu_and_stays_there():
    box = trimesh.creation.box([0.8, 0.5, 0.6])
    cam = PinholeCamera.look(20.0, -15.0, 40.0, 64, 64, position=(-0.9, -2.3, 0.7))
    T = np.eye(4)
    out = {}
    for dev in ("cpu", "cuda"):
        samples = soft_samples(box, 2048, device=dev)
        pose = SoftPose.around(T, device=dev)
        r = soft_render(samples, pose, cam)
        assert r.silhouette.device.type == dev
        r.silhouette.sum().backward()
        assert pose.translation.grad is not None and pose.translation.grad.device.type == dev
        out[dev] = (r.silhouette.detach().cpu(), pose.translation.grad.cpu())
    assert torch.allclose(out["cpu"][0], out["cuda"][0], atol=1e-4)
    assert torch.allclose(out["cpu"][1], out["cuda"][1], rtol=1e-3, atol=1e-3)


@needs_cuda
def test_render_compare_on_cuda_places_the_object_like_the_cpu(tmp_path):
    T = placed_on_floor("chair", 30.0, 2.2, 20.0)
    inputs = render_inputs([("object_0", "chair", T)], height=128)
    placed = {}
    for dev in ("cpu", "cuda"):
        state = run_stages(inputs, load_config(overrides=[f"device={dev}"]), STAGES, tmp_path, {"object_0": "chair"})
        placed[dev] = state.objects["object_0"].T
    assert np.linalg.norm(placed["cpu"][:3, 3] - placed["cuda"][:3, 3]) < 0.02
