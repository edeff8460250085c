"""Alignment-VGGT (paper section 3.2): the aggregator and the camera head with its scale head.

Input per object: frame 0 the panorama crop, frames 1..V the asset's reference renders,
all [3, img_size, img_size] in [0, 1]; the known cameras (`decode.condition_encodings`)
and depths. Output: per-iteration pose encodings of every frame and the scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from models.avggt.aggregator import Aggregator
from models.avggt.config import AVGGTConfig
from models.avggt.heads import CameraHead


@dataclass
class AVGGTOutput:
    """pose_list: one [B, S, 9] per refinement iteration (last is best); scale_list: the
    matching [B, S, 3] scales (empty without the scale head)."""

    pose_list: list[torch.Tensor]
    scale_list: list[torch.Tensor]

    @property
    def poses(self) -> torch.Tensor:
        return self.pose_list[-1]

    @property
    def scale(self) -> torch.Tensor:
        """[B, 3]: the crop frame's scale token, the one the object gets (spec 8)."""
        return self.scale_list[-1][:, 0]


class AlignmentVGGT(nn.Module):
    def __init__(self, cfg: AVGGTConfig):
        super().__init__()
        self.cfg = cfg
        self.aggregator = Aggregator(cfg)
        self.camera_head = CameraHead(cfg)

    def forward(
        self,
        images: torch.Tensor,
        pose_enc: torch.Tensor | None = None,
        pose_known: torch.Tensor | None = None,
        depth: torch.Tensor | None = None,
        depth_known: torch.Tensor | None = None,
    ) -> AVGGTOutput:
        """images [B, S, 3, H, W] in [0, 1]; pose_enc [B, S, 9] / pose_known [B, S];
        depth [B, S, H, W] / depth_known [B, S] (see `Aggregator.forward`)."""
        tokens, _ = self.aggregator(images, pose_enc, pose_known, depth, depth_known)
        # The head runs in fp32 whatever autocast the caller chose (as VGGT does).
        device_type = images.device.type if images.device.type in ("cuda", "cpu") else "cpu"
        with torch.autocast(device_type=device_type, enabled=False):
            states = self.camera_head(tokens[-1].float())
        return AVGGTOutput([s[..., :9] for s in states], [s[..., 9:] for s in states] if self.cfg.scale_head else [])
