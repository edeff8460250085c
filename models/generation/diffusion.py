"""`text.backend=diffusion`: a panorama from a Stable-Diffusion-class text-to-image model
through `diffusers`, from a local folder (`pipeline.backends.PANORAMA_DIFFUSION`).

The folder is a diffusers `StableDiffusionPipeline` (model_index.json, unet/, vae/,
text_encoder/, tokenizer/, scheduler/); Diffusion360's base pass (its `sd-base`
folder) and SD checkpoints merged with an equirectangular LoRA have that layout.

Seam: every convolution of the UNet and the VAE wraps its input horizontally (columns
pad circularly, rows with zeros), so the latent and the decoded image are periodic in
longitude and the first and last columns of the panorama continue each other. The
output is (size, 2 size, 3) uint8, both sides rounded down to what the model's
downsampling allows.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from models.cache import ModelCache, torch_device
from pipeline.backends import PANORAMA_DIFFUSION
from pipeline.device import resolve_device
from pipeline.errors import Pano3DError
from pipeline.registry import ModelWeights, weight_path

_cache = ModelCache()


def _seam_forward(conv: Any, x: Any) -> Any:
    import torch.nn.functional as F

    ph, pw = conv.padding
    x = F.pad(F.pad(x, (pw, pw, 0, 0), mode="circular"), (0, 0, ph, ph))
    return F.conv2d(x, conv.weight, conv.bias, conv.stride, 0, conv.dilation, conv.groups)


def wrap_longitude(module: Any) -> int:
    """Make every padded Conv2d of `module` pad its columns circularly (rows stay
    zero-padded); returns how many were changed."""
    import functools

    import torch

    n = 0
    for conv in module.modules():
        if isinstance(conv, torch.nn.Conv2d) and isinstance(conv.padding, tuple) and conv.padding[1] > 0:
            # An instance attribute: nn.Module.__call__ runs it instead of Conv2d.forward.
            conv.forward = functools.partial(_seam_forward, conv)  # type: ignore[method-assign]
            n += 1
    return n


def load(weights: ModelWeights, on: Any) -> Any:
    """The diffusers pipeline in `weights`' folder on torch device `on` (a torch.device or
    its name; float16 on CUDA), its convolutions wrapped in longitude; cached per
    (folder, time, device)."""
    import diffusers
    import torch

    folder = weight_path(weights)
    fetch = f"fetch it on a machine with internet: `{weights.fetch_command()}`"
    index = folder / "model_index.json"
    if not index.is_file():
        raise Pano3DError(f"no diffusers pipeline in {folder} (no model_index.json; {weights.source}); {fetch}")
    on = torch_device(on)
    key = (str(folder.resolve()), index.stat().st_mtime, str(on))

    def read() -> Any:
        dtype = torch.float16 if on.type == "cuda" else torch.float32
        try:
            pipe = diffusers.StableDiffusionPipeline.from_pretrained(
                folder, local_files_only=True, dtype=dtype, safety_checker=None, requires_safety_checker=False
            )
        except Exception as exc:  # a missing component, a truncated file: the user must replace the folder
            raise Pano3DError(
                f"{folder} does not load as a StableDiffusionPipeline ({type(exc).__name__}: {exc}); {fetch}"
            ) from None
        wrap_longitude(pipe.unet)
        wrap_longitude(pipe.vae)
        pipe.set_progress_bar_config(disable=True)
        return pipe.to(on)

    return _cache.get_or_load(key, read)


def check(folder: Path, on: str = "cpu") -> None:
    """``pano3d models``' check (and a worker's warm-up): the folder loads as a pipeline
    on device `on`, into the cache."""
    load(dataclasses.replace(PANORAMA_DIFFUSION, path=str(folder.resolve())), on)


def panorama_size(pipe: Any, size: int) -> tuple[int, int]:
    """(height, width = 2 height) nearest below `size` rows that the UNet's downsampling
    allows (a multiple of the VAE factor times 2 ** (number of UNet downsamplings))."""
    multiple = int(pipe.vae_scale_factor) * 2 ** (len(pipe.unet.config.block_out_channels) - 1)
    height = max(multiple, size // multiple * multiple)
    return height, 2 * height


def generate(
    prompt: str, seed: int, size: int, steps: int = 30, guidance: float = 7.5, device: str = "auto"
) -> np.ndarray:
    """(h, 2h, 3) uint8 equirectangular panorama for `prompt` (h: `panorama_size`), seeded,
    on the `device` setting's torch device (`pipeline.device`)."""
    import torch

    pipe = load(PANORAMA_DIFFUSION, resolve_device(device))
    height, width = panorama_size(pipe, size)
    generator = torch.Generator(device="cpu").manual_seed(seed)
    out = pipe(
        prompt,
        height=height,
        width=width,
        num_inference_steps=steps,
        guidance_scale=guidance,
        generator=generator,
        output_type="np",
    ).images[0]
    return np.round(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8)
