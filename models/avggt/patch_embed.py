"""Per-frame patch embeddings of the aggregator (vggt_spec.md section 2.2).

`DinoPatchEmbed` is VGGT-1B's `aggregator.patch_embed`: a whole DINOv2 ViT with register
tokens whose final-normed patch tokens are kept. `ConvPatchEmbed` is the cheap option
for small models (one strided convolution; the aggregator's RoPE gives the positions).
Both map images [N, 3, H, W] (ImageNet-normalised) to patch tokens [N, h*w, C],
h = H / patch, w = W / patch, row-major.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from models.avggt.layers import Block


class PatchProj(nn.Module):
    """Conv2d(in_chans -> dim, kernel = stride = patch); keys `proj.weight` / `proj.bias`."""

    def __init__(self, in_chans: int, dim: int, patch: int):
        super().__init__()
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[N, in_chans, H, W] -> [N, h*w, dim]."""
        return self.proj(x).flatten(2).transpose(1, 2)


class ConvPatchEmbed(nn.Module):
    """Key `patch_embed.proj.*` under the aggregator's `patch_embed` (like upstream's conv option)."""

    def __init__(self, dim: int, patch: int):
        super().__init__()
        self.patch_embed = PatchProj(3, dim, patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.patch_embed(x)


class DinoPatchEmbed(nn.Module):
    """DINOv2 ViT with `num_registers` register tokens (ViT-L/14 + 4 registers in VGGT-1B).

    Forward: patchify, prepend CLS, add the position embedding (bicubic, antialiased
    resampling of the base grid when the input grid differs), insert the registers
    after CLS, run the blocks, final LayerNorm, drop CLS and registers.
    """

    def __init__(
        self,
        dim: int,
        depth: int,
        num_heads: int,
        patch: int,
        base_grid: int,
        num_registers: int = 4,
        mlp_ratio: float = 4.0,
    ):
        super().__init__()
        self.base_grid = base_grid
        self.num_registers = num_registers
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + base_grid * base_grid, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_registers, dim))
        # Unused at inference; kept (frozen) because the checkpoint stores it.
        self.mask_token = nn.Parameter(torch.zeros(1, dim), requires_grad=False)
        self.patch_embed = PatchProj(3, dim, patch)
        self.blocks = nn.ModuleList(
            Block(dim, num_heads, mlp_ratio=mlp_ratio, qk_norm=False, norm_eps=1e-6, init_values=1.0)
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        if not self.pos_embed.is_meta:
            nn.init.trunc_normal_(self.pos_embed, std=0.02)
            nn.init.normal_(self.cls_token, std=1e-6)
            nn.init.normal_(self.register_tokens, std=1e-6)

    def _positions(self, h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
        """[1, 1 + h*w, C] position embedding for an h x w grid."""
        if h == self.base_grid and w == self.base_grid:
            return self.pos_embed.to(dtype)
        cls_pos, grid = self.pos_embed[:, :1], self.pos_embed[:, 1:].float()
        c = grid.shape[-1]
        grid = grid.reshape(1, self.base_grid, self.base_grid, c).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", antialias=True, align_corners=False)
        grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, c)
        return torch.cat([cls_pos, grid.to(cls_pos.dtype)], dim=1).to(dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, height, width = x.shape
        h, w = height // self.patch_embed.proj.kernel_size[0], width // self.patch_embed.proj.kernel_size[1]
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(n, -1, -1), tokens], dim=1) + self._positions(h, w, tokens.dtype)
        tokens = torch.cat([tokens[:, :1], self.register_tokens.expand(n, -1, -1), tokens[:, 1:]], dim=1)
        for block in self.blocks:
            tokens = block(tokens)
        return self.norm(tokens)[:, 1 + self.num_registers :]
