"""The torch device of a run, from the `device` setting (`pipeline.config.PipelineConfig`).

`auto` is the first CUDA device when torch sees one, else the CPU; `cpu`, `cuda` and
`cuda:N` are what they say, and asking for CUDA where there is none (or for an index
past the last GPU) is a `Pano3DError` that the runner raises before any stage runs.
Every torch code path (the soft renderer, render-compare and its refinement, the
pseudo-geometry fit, the learned models) creates its tensors on this device: the
stages pass it down, and the renderer and fits follow the device of their inputs.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

from pipeline.errors import Pano3DError

if TYPE_CHECKING:  # the config validates the setting without importing torch
    import torch

#: What the setting accepts.
DEVICE_PATTERN = r"^(auto|cpu|cuda(:[0-9]+)?)$"


def resolve_device(setting: str) -> torch.device:
    """The torch.device `setting` names (module docstring); Pano3DError when it asks for
    a CUDA device this machine does not have."""
    import torch

    if not re.match(DEVICE_PATTERN, setting):
        raise Pano3DError(f"device must be auto, cpu, cuda or cuda:N, not {setting!r}")
    if setting == "auto":
        return torch.device("cuda:0" if torch.cuda.is_available() else "cpu")
    if setting == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise Pano3DError(
            f"device={setting} but torch sees no CUDA device here (torch {torch.__version__}, "
            f"CUDA build: {torch.version.cuda or 'no'}); use device=auto or device=cpu, "
            "or run on a GPU worker"
        )
    index = int(setting.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise Pano3DError(
            f"device={setting} but this machine has {torch.cuda.device_count()} CUDA device(s) "
            f"(cuda:0 to cuda:{torch.cuda.device_count() - 1})"
        )
    return torch.device("cuda", index)
