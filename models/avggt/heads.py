"""Camera head with iterative adaLN refinement, and the anisotropic scale head
(vggt_spec.md sections 3 and 8).

Per frame the head reads the camera token of the aggregator's last output and refines a
9-d pose encoding (absT_quaR_FoV: world-to-camera translation, quaternion (x, y, z, w),
FoV_h, FoV_w) over `head_iterations` steps; with the scale head the state is 12-d, the
last three the anisotropic scale (sx, sy, sz) of the asset's local axes.
"""

from __future__ import annotations

import torch
from torch import nn

from models.avggt.config import AVGGTConfig
from models.avggt.layers import Block, Mlp


def activate(enc: torch.Tensor) -> torch.Tensor:
    """[..., 9 or 12] pre-activation -> activated: translation and quaternion unchanged
    (the quaternion stays un-normalised), ReLU on everything from index 7 (FoV and, as
    in the authors' release, the scale)."""
    return torch.cat([enc[..., :7], torch.relu(enc[..., 7:])], dim=-1)


class CameraHead(nn.Module):
    """Aggregator tokens [B, S, P, 2C] -> list of `head_iterations` activated encodings [B, S, 9 (+3)]."""

    def __init__(self, cfg: AVGGTConfig):
        super().__init__()
        dim = 2 * cfg.embed_dim
        self.cfg = cfg
        self.token_norm = nn.LayerNorm(dim, eps=1e-5)
        self.trunk = nn.Sequential(
            *(
                Block(dim, cfg.head_heads, mlp_ratio=cfg.mlp_ratio, qk_norm=False, norm_eps=1e-5, init_values=0.01)
                for _ in range(cfg.head_depth)
            )
        )
        self.trunk_norm = nn.LayerNorm(dim, eps=1e-5)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, cfg.pose_dim))
        self.embed_pose = nn.Linear(cfg.pose_dim, dim)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim))
        self.adaln_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim, dim // 2, cfg.pose_dim)
        if cfg.scale_head:
            self.empty_scale_tokens = nn.Parameter(torch.ones(1, 1, 3))
            self.embed_scale = nn.Linear(3, dim)
            self.scale_branch = Mlp(dim, dim // 2, 3)
            if not self.embed_scale.weight.is_meta:
                # Zero scale paths: the pose path starts exactly as VGGT's, the scale at (1, 1, 1).
                for layer in (self.embed_scale, self.scale_branch.fc2):
                    nn.init.zeros_(layer.weight)
                    nn.init.zeros_(layer.bias)

    def forward(self, tokens: torch.Tensor) -> list[torch.Tensor]:
        """tokens: the aggregator's last output [B, S, P, 2C] (token 0 of each frame is its camera token)."""
        c = self.token_norm(tokens[:, :, 0])  # [B, S, 2C], fixed over the iterations
        b, s, _ = c.shape
        scale_head = self.cfg.scale_head
        state = None  # accumulated pre-activation estimate [B, S, 9 (+3)]
        outputs = []
        for _ in range(self.cfg.head_iterations):
            if state is None:
                m = self.embed_pose(self.empty_pose_tokens.expand(b, s, -1))
                if scale_head:
                    m = m + self.embed_scale(self.empty_scale_tokens.expand(b, s, -1))
            else:
                fed = state.detach()
                m = self.embed_pose(fed[..., :9])
                if scale_head:
                    m = m + self.embed_scale(fed[..., 9:])
            shift, scale, gate = self.poseLN_modulation(m).chunk(3, dim=-1)
            h = gate * (self.adaln_norm(c) * (1 + scale) + shift) + c
            h = self.trunk_norm(self.trunk(h))  # attention across the S camera tokens of one object
            delta = self.pose_branch(h)
            if scale_head:
                delta = torch.cat([delta, self.scale_branch(h)], dim=-1)
            if state is None:
                state = delta
                if scale_head:
                    state = torch.cat([state[..., :9], 1.0 + state[..., 9:]], dim=-1)
            else:
                state = state + delta
            outputs.append(activate(state))
        return outputs
