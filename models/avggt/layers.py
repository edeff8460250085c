"""Transformer parts of VGGT (vggt_spec.md sections 2.4, 2.5, 3.1).

Attribute names follow the published VGGT-1B state dict, so that a block here has the
keys `norm1`, `attn.qkv`, `attn.q_norm`, `attn.k_norm`, `attn.proj`, `ls1.gamma`,
`norm2`, `mlp.fc1`, `mlp.fc2`, `ls2.gamma`. Without QK-norm, `q_norm` / `k_norm` are
parameter-free identities (the DINO and camera-trunk blocks have no such keys).

Token tensors are [N, L, C]: N sequences (frames for frame attention, batch elements for
global attention), L tokens, C channels. Positions are [N, L, 2] integer (row, col).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class LayerScale(nn.Module):
    """Per-channel residual scale gamma (C,)."""

    def __init__(self, dim: int, init_value: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_value)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    """fc1 -> GELU (exact erf) -> fc2."""

    def __init__(self, dim_in: int, hidden: int, dim_out: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim_in, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim_out if dim_out is not None else dim_in)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Rope2D(nn.Module):
    """2-D rotary position embedding (spec 2.4), no parameters.

    The head vector's first half is rotated by the row coordinate, the second half by
    the column; inside each half the non-interleaved rotate-half convention with
    frequencies base**(-2j/half) for j < half/2. Position (0, 0) is the identity, which
    is what the special tokens get.
    """

    def __init__(self, base: float = 100.0):
        super().__init__()
        self.base = float(base)

    def _rotate(self, u: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        # u [N, h, L, d] with d even; p [N, L] integer positions.
        d = u.shape[-1]
        freqs = self.base ** (-torch.arange(0, d, 2, device=u.device, dtype=torch.float32) / d)  # (d/2,)
        angles = p.to(torch.float32)[..., None] * freqs  # [N, L, d/2]
        angles = torch.cat([angles, angles], dim=-1).to(u.dtype)[:, None]  # [N, 1, L, d]
        half = d // 2
        rotated = torch.cat([-u[..., half:], u[..., :half]], dim=-1)
        return u * angles.cos() + rotated * angles.sin()

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """x [N, heads, L, head_dim] (head_dim divisible by 4), pos [N, L, 2] -> same shape as x."""
        half = x.shape[-1] // 2
        return torch.cat([self._rotate(x[..., :half], pos[..., 0]), self._rotate(x[..., half:], pos[..., 1])], dim=-1)


class Attention(nn.Module):
    """Multi-head self-attention; qkv output features ordered (3, heads, head_dim)."""

    def __init__(self, dim: int, num_heads: int, *, qk_norm: bool = False, norm_eps: float = 1e-5):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"attention width {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None, rope: Rope2D | None = None) -> torch.Tensor:
        """x [N, L, C] -> [N, L, C]; RoPE (when given with positions) after QK-norm."""
        n, length, c = x.shape
        qkv = self.qkv(x).reshape(n, length, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # each [N, heads, L, head_dim]
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None and pos is not None:
            q, k = rope(q, pos), rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(n, length, c))


class Block(nn.Module):
    """Pre-norm ViT block: x + ls1(attn(norm1 x)), then + ls2(mlp(norm2 x))."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        *,
        mlp_ratio: float = 4.0,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        init_values: float = 0.01,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm, norm_eps=1e-5)
        self.ls1 = LayerScale(dim, init_values)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values)

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None, rope: Rope2D | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos, rope))
        return x + self.ls2(self.mlp(self.norm2(x)))
