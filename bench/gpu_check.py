"""GPU check of the torch parts: each one on `--device` and on the CPU, same inputs,
printing the largest difference of their outputs and the speed-up.

- the soft renderer: forward and backward of 8 poses of a 4096-sample box at 64 px
  (outputs: silhouette, depth, the translation gradient);
- render-compare: `align_render_compare` of a chair seen with depth in a ray-cast
  panorama (the test suite's scene, tests/align_helpers.py) at the default settings
  (output: the placement T; a GPU's other summation order may end the Adam run
  a little apart, so compare its difference with the centimetres that matter);
- the Gaussian rasterizer: 20 000 random Gaussians into a 256 px pinhole (rgb, alpha);
- the learned models in $PANO3D_MODELS_DIR (docs/models.md), HorizonNet's on a
  1024 x 512 panorama; `--tiny` builds the test suite's tiny random-initialised ones in
  a temporary folder instead (for a machine without the weights).

With `--device cpu` it compares the CPU with itself and says so: the differences are
then 0 and the speed-up about 1, which checks the script, not a GPU.

    python bench/gpu_check.py --device cuda [--tiny] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def _inputs(name: str, model, rng: np.random.Generator) -> dict:
    """The model's forward inputs at its usual size (tiny models: their own)."""
    if name == "grounding-dino":
        from models.perception import grounding, loading
        from pipeline.backends import GROUNDING_DINO

        side = 128 if model.config.d_model <= 64 else 800
        tokenizer = loading.load_tokenizer(GROUNDING_DINO)
        prompt = grounding.prompts(tokenizer, ["chair", "table", "sofa"], int(model.config.max_text_len))[0]
        image = rng.integers(0, 255, (side, side, 3), dtype=np.uint8)
        return {
            "pixel_values": grounding.normalised(image),
            "pixel_mask": torch.ones((1, side, side), dtype=torch.long),
            "input_ids": prompt.input_ids,
            "attention_mask": prompt.attention_mask,
            "token_type_ids": prompt.token_type_ids,
        }
    if name == "sam":
        size = int(model.config.vision_config.image_size)
        boxes = torch.tensor([[[0.1, 0.1, 0.6, 0.7], [0.3, 0.2, 0.9, 0.9]]]) * size
        return {"pixel_values": torch.rand(1, 3, size, size), "input_boxes": boxes, "multimask_output": False}
    if name == "horizonnet":
        return {"x": torch.rand(1, 3, 512, 1024, generator=torch.Generator().manual_seed(0))}
    side = 56 if model.config.backbone_config.hidden_size <= 64 else 518
    return {"pixel_values": torch.rand(1, 3, side, side)}


def _outputs(name: str, out) -> list[torch.Tensor]:
    if name == "grounding-dino":
        return [out.logits, out.pred_boxes]
    if name == "sam":
        return [out.pred_masks, out.iou_scores]
    if name == "horizonnet":
        return list(out)  # bon, cor
    return [out.predicted_depth]


def _difference(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest |a - b| over finite entries (Grounding DINO's logits are -inf past the prompt);
    inf when the two disagree on which entries are finite."""
    a, b = a.float().cpu(), b.float().cpu()
    finite = torch.isfinite(a)
    if not torch.equal(finite, torch.isfinite(b)):
        return float("inf")
    return float((a[finite] - b[finite]).abs().max()) if finite.any() else 0.0


def _timed(model, inputs: dict, device: str, repeats: int) -> tuple[list[torch.Tensor], float]:
    moved = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in inputs.items()}
    times = []
    with torch.no_grad():
        for k in range(repeats + 1):  # the first run warms up (kernels, allocator)
            t = time.perf_counter()
            out = model(**moved)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            if k:
                times.append(time.perf_counter() - t)
    return out, statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda", help="device to compare with the CPU (cuda, cuda:N, cpu)")
    parser.add_argument("--tiny", action="store_true", help="use tiny random-initialised models (no weights needed)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per model and device (median)")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("no CUDA device here; run with --device cpu to check the script", file=sys.stderr)
        return 2
    if args.tiny:
        sys.path.insert(0, str(REPO / "tests"))
        from horizon_helpers import save_checkpoint, tiny_net
        from perception_helpers import save_perception_models

        with tempfile.TemporaryDirectory(prefix="pano3d-tiny-") as folder:
            os.environ["PANO3D_MODELS_DIR"] = str(save_perception_models(Path(folder)))
            save_checkpoint(tiny_net(), Path(folder))
            return _compare(args)
    return _compare(args)


def _synchronise(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _median_time(run, device: str, repeats: int):
    """run()'s last result and its median wall time over `repeats` runs after one warm-up."""
    times = []
    for k in range(repeats + 1):
        t = time.perf_counter()
        out = run()
        _synchronise(device)
        if k:
            times.append(time.perf_counter() - t)
    return out, statistics.median(times)


def _soft_render(device: str):
    import trimesh

    from pipeline.geometry.camera import PinholeCamera
    from pipeline.geometry.transforms import affine_from_rts, yaw_matrix
    from pipeline.render.soft import SoftPose, soft_render, soft_samples

    box = trimesh.creation.box([0.8, 0.5, 0.6])
    camera = PinholeCamera.look(20.0, -15.0, 40.0, 64, 64, position=(-0.9, -2.3, 0.7))
    T = np.stack([affine_from_rts(yaw_matrix(0.3 * k), [0.02 * k, 0.0, 0.0], 1.0) for k in range(8)])
    samples = soft_samples(box, 4096, device=device)

    def run() -> list[torch.Tensor]:
        pose = SoftPose.around(T, device=device)
        r = soft_render(samples, pose, camera)
        (r.silhouette.sum() + r.depth.sum()).backward()
        assert pose.translation.grad is not None
        return [r.silhouette.detach(), r.depth.detach(), pose.translation.grad]

    return run


def _render_compare(device: str):
    sys.path.insert(0, str(REPO / "tests"))
    from align_helpers import placed_on_floor, render_inputs, run_stages

    from pipeline.align.render_compare import RenderCompareSettings, align_render_compare
    from pipeline.assets import AssetLibrary
    from pipeline.config import PipelineConfig
    from pipeline.scene import Asset
    from pipeline.stages.align import Targets

    inputs = render_inputs([("object_0", "chair", placed_on_floor("chair", 30.0, 2.2, 20.0))])
    with tempfile.TemporaryDirectory(prefix="pano3d-gpu-check-") as work:
        state = run_stages(inputs, PipelineConfig(), {"depth": "given", "crops": "perspective"}, Path(work))
    lib = AssetLibrary.default()
    mesh = lib.load("chair")
    obj = state.objects["object_0"]
    obj.asset = Asset("library:chair", mesh)
    config = PipelineConfig().align
    target = Targets(state, config.resolution, config.samples, 0, library=lib, device=device)(obj)

    def run() -> list[torch.Tensor]:
        T, _ = align_render_compare(mesh, target, settings=RenderCompareSettings())
        return [torch.as_tensor(T)]

    return run


def _gaussians(device: str):
    from pipeline.geometry.camera import PinholeCamera
    from pipeline.geometry.gaussians import Gaussians
    from pipeline.render.splat import render_gaussians

    rng = np.random.default_rng(0)
    n = 20_000
    g = Gaussians(
        means=rng.uniform([-1, 2, -1], [1, 4, 1], (n, 3)),
        log_scales=np.log(rng.uniform(0.005, 0.05, (n, 3))),
        quats=rng.normal(size=(n, 4)) / 2.0,
        opacity_logits=rng.normal(0.0, 2.0, (n, 1)),
        sh_dc=rng.normal(0.0, 1.0, (n, 3)),
        sh_rest=np.zeros((n, 0, 3)),
    )
    camera = PinholeCamera.look(0.0, 0.0, 60.0, 256)

    def run() -> list[torch.Tensor]:
        r = render_gaussians(g, camera, device=device)
        return [torch.as_tensor(r.rgb), torch.as_tensor(r.alpha)]

    return run


#: The torch parts that are not learned models: name -> builder of a run on one device.
PARTS = {"soft-render": _soft_render, "render-compare": _render_compare, "gaussian-splat": _gaussians}


def _compare(args: argparse.Namespace) -> int:
    from models.layout import loading as layout_loading
    from models.perception import loading
    from pipeline.backends import DEPTH_ANYTHING, GROUNDING_DINO, SAM
    from pipeline.errors import Pano3DError

    if args.device == "cpu":
        print(
            "--device cpu: comparing the CPU with itself (differences 0, speed-up about 1): this checks the script only"
        )
    print(f"torch {torch.__version__}, models from {os.environ.get('PANO3D_MODELS_DIR', '(default folder)')}")
    print(f"{'part':<16} {'max |diff|':>12} {'cpu ms':>10} {args.device + ' ms':>12} {'speed-up':>9}")
    for name, build in PARTS.items():
        cpu_out, cpu_s = _median_time(build("cpu"), "cpu", args.repeats)
        dev_out, dev_s = _median_time(build(args.device), args.device, args.repeats)
        diff = max(_difference(a, b) for a, b in zip(cpu_out, dev_out))
        print(f"{name:<16} {diff:>12.3g} {cpu_s * 1e3:>10.1f} {dev_s * 1e3:>12.1f} {cpu_s / dev_s:>8.2f}x")

    def transformers_model(weights, cls):
        return lambda on: loading.load_model(weights, cls, on=on)

    models = [
        ("grounding-dino", transformers_model(GROUNDING_DINO, "GroundingDinoForObjectDetection")),
        ("sam", transformers_model(SAM, "SamModel")),
        ("depth-anything", transformers_model(DEPTH_ANYTHING, "DepthAnythingForDepthEstimation")),
        ("horizonnet", lambda on: layout_loading.load(on=on)),
    ]
    for name, load in models:
        try:
            cpu_model = load("cpu")
            dev_model = load(args.device)
        except Pano3DError as exc:
            print(f"{name:<16} skipped: {exc}")
            continue
        inputs = _inputs(name, cpu_model, np.random.default_rng(0))
        cpu_out, cpu_s = _timed(cpu_model, inputs, "cpu", args.repeats)
        dev_out, dev_s = _timed(dev_model, inputs, args.device, args.repeats)
        diff = max(_difference(a, b) for a, b in zip(_outputs(name, cpu_out), _outputs(name, dev_out)))
        print(f"{name:<16} {diff:>12.3g} {cpu_s * 1e3:>10.1f} {dev_s * 1e3:>12.1f} {cpu_s / dev_s:>8.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
