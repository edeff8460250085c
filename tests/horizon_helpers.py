"""Tiny HorizonNets of the production class (`models.layout.horizonnet.HorizonNet`, small
widths, one block per stage, a small LSTM), saved in the release's checkpoint format
where `background.layout=horizon` looks for them."""

from __future__ import annotations

import math
from pathlib import Path

import torch

from models.layout.horizonnet import STEP_COLS, HorizonNet
from pipeline.backends import HORIZONNET

TINY = {"backbone": "resnet50", "use_rnn": True, "width": 8, "blocks": [1, 1, 1, 1], "rnn_hidden": 16}


def tiny_net(seed: int = 0) -> HorizonNet:
    torch.manual_seed(seed)
    return HorizonNet(**TINY).eval()


def constant_net(floor: float, ceiling: float, corner_logit: float = -10.0) -> HorizonNet:
    """A tiny HorizonNet whose every column says: floor boundary `floor` radians below
    the horizon, ceiling boundary `ceiling` above it, corner logit `corner_logit` (its
    last layer's weights zero, the values in its bias)."""
    net = tiny_net()
    with torch.no_grad():
        net.linear.weight.zero_()
        bias = torch.tensor([corner_logit] * STEP_COLS + [-ceiling] * STEP_COLS + [floor] * STEP_COLS)
        net.linear.bias.copy_(bias)
    return net


def save_checkpoint(net: HorizonNet, models_dir: Path, kwargs: dict | None = None) -> Path:
    """`net` saved as the release saves a checkpoint (a dict of args, kwargs and state_dict)
    at the path `pipeline.backends.HORIZONNET` names under `models_dir`."""
    path = models_dir / HORIZONNET.path
    path.parent.mkdir(parents=True, exist_ok=True)
    ckpt = {"args": {"id": "tiny", "lr": 1e-4}, "kwargs": dict(kwargs or TINY), "state_dict": net.state_dict()}
    torch.save(ckpt, path)
    return path


#: Half a degree below the horizon: a floor boundary there puts the walls 115 camera heights away.
FAR_FLOOR = math.radians(0.5)
