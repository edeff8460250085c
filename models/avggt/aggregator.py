"""The aggregator (vggt_spec.md sections 2 and 7): per-frame patch tokens, camera and
register tokens, alternating frame / global attention, and the conditioning of the
views whose cameras and depth are known.

Frames: S views of one object, frame 0 the reference frame. In Alignment-VGGT frame 0 is
the panorama crop and frames 1..V the asset's reference renders (paper section 3.2).
Frame 0 gets slot 0 of the camera / register tokens, every other frame slot 1.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from models.avggt.config import AVGGTConfig
from models.avggt.layers import Block, Rope2D
from models.avggt.patch_embed import ConvPatchEmbed, DinoPatchEmbed, PatchProj

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def token_positions(n: int, h: int, w: int, n_special: int, device: torch.device) -> torch.Tensor:
    """[n, n_special + h*w, 2] RoPE positions: (row + 1, col + 1) for patches (row-major), (0, 0) for specials."""
    rows, cols = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    patches = torch.stack([rows.reshape(-1), cols.reshape(-1)], dim=-1) + 1
    pos = torch.cat([torch.zeros(n_special, 2, dtype=patches.dtype, device=device), patches])
    return pos[None].expand(n, -1, -1)


def normalise_depth(depth: torch.Tensor, known: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth conditioning input (spec 7, depth steps 1-3).

    depth [B, S, H, W] (any unit; NaN, inf or <= 0 is unknown), known [B, S] bool
    -> (depth over the mean valid depth of the known frames of its batch element, zero
    where invalid, [B, S, H, W]; validity mask [B, S, H, W] float).
    """
    valid = torch.isfinite(depth) & (depth > 0) & known[..., None, None]
    d = torch.where(valid, depth, torch.zeros((), dtype=depth.dtype, device=depth.device))
    count = valid.flatten(1).sum(1).clamp(min=1)
    mean = (d.flatten(1).sum(1) / count).clamp(min=1e-6)
    return d / mean[:, None, None, None], valid.to(depth.dtype)


class Aggregator(nn.Module):
    """Images [B, S, 3, H, W] in [0, 1] (+ optional conditioning) -> list of [B, S, P, 2C].

    P = 1 + num_register_tokens + (H/p)(W/p) tokens per frame, `patch_start_idx` of them
    special. Element i of the list is [frame-block-i output | global-block-i output]
    along channels; only the last is returned unless `return_all`.
    """

    _resnet_mean: torch.Tensor  # buffers (register_buffer in __init__)
    _resnet_std: torch.Tensor

    def __init__(self, cfg: AVGGTConfig):
        super().__init__()
        c = cfg.embed_dim
        self.cfg = cfg
        self.patch_embed: DinoPatchEmbed | ConvPatchEmbed
        if cfg.patch_embed == "dinov2":
            self.patch_embed = DinoPatchEmbed(
                c, cfg.dino_depth, cfg.dino_heads, cfg.patch_size, cfg.dino_grid, cfg.dino_registers, cfg.mlp_ratio
            )
        else:
            self.patch_embed = ConvPatchEmbed(c, cfg.patch_size)
        self.rope = Rope2D(cfg.rope_base)
        self.frame_blocks = nn.ModuleList(self._block() for _ in range(cfg.depth))
        self.global_blocks = nn.ModuleList(self._block() for _ in range(cfg.depth))
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, c))
        self.register_token = nn.Parameter(torch.zeros(1, 2, cfg.num_register_tokens, c))
        self.patch_start_idx = 1 + cfg.num_register_tokens
        if cfg.conditioning:
            self.pose_embeddings = nn.ModuleList(nn.Linear(cfg.pose_dim, c) for _ in range(cfg.depth + 1))
            adapters = [nn.Linear(c, c) for _ in range(cfg.depth + 1)]
            self.camera_adapters = nn.ModuleList(adapters)
            self.depth_patch_embed = PatchProj(2, c, cfg.patch_size)
            self.depth_placeholder = nn.Parameter(torch.zeros(1, 1, c))
        self.register_buffer("_resnet_mean", torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1), persistent=False)
        self.gradient_checkpointing = False
        if not self.camera_token.is_meta:
            nn.init.normal_(self.camera_token, std=1e-6)
            nn.init.normal_(self.register_token, std=1e-6)
            if cfg.conditioning:
                # Zero adapters: the conditioned model starts as the unconditioned one (spec 7.7).
                for adapter in adapters:
                    nn.init.zeros_(adapter.weight)
                    nn.init.zeros_(adapter.bias)

    def _block(self) -> Block:
        cfg = self.cfg
        return Block(
            cfg.embed_dim, cfg.num_heads, mlp_ratio=cfg.mlp_ratio, qk_norm=True, norm_eps=1e-5, init_values=0.01
        )

    def _special_tokens(self, b: int, s: int) -> torch.Tensor:
        """[B, S, 1 + R, C]: slot 0 for frame 0, slot 1 for frames 1..S-1."""

        def per_frame(token: torch.Tensor) -> torch.Tensor:
            first = token[:, :1].expand(b, 1, -1, -1)
            rest = token[:, 1:].expand(b, s - 1, -1, -1)
            return torch.cat([first, rest], dim=1)

        return torch.cat([per_frame(self.camera_token), per_frame(self.register_token)], dim=2)

    def _run(self, block: nn.Module, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        if self.gradient_checkpointing and self.training:
            return checkpoint(block, x, pos, self.rope, use_reentrant=False)
        return block(x, pos, self.rope)

    def forward(
        self,
        images: torch.Tensor,
        pose_enc: torch.Tensor | None = None,
        pose_known: torch.Tensor | None = None,
        depth: torch.Tensor | None = None,
        depth_known: torch.Tensor | None = None,
        return_all: bool = False,
    ) -> tuple[list[torch.Tensor], int]:
        """images [B, S, 3, H, W] in [0, 1]; pose_enc [B, S, 9] known cameras (absT_quaR_FoV,
        in the frame `decode.condition_encodings` defines) with pose_known [B, S] bool;
        depth [B, S, H, W] with depth_known [B, S] bool. The conditioning inputs are
        ignored without `cfg.conditioning`; absent ones count as unknown for every frame.
        """
        b, s, _, height, width = images.shape
        p = self.cfg.patch_size
        if height % p or width % p:
            raise ValueError(f"image size {height}x{width} is not a multiple of the patch size {p}")
        h, w = height // p, width // p
        x = ((images - self._resnet_mean) / self._resnet_std).reshape(b * s, 3, height, width)
        patches = self.patch_embed(x)  # [B*S, h*w, C]
        c = patches.shape[-1]
        cond = None
        if self.cfg.conditioning:
            patches = patches + self._depth_tokens(b, s, height, width, depth, depth_known).reshape(b * s, -1, c)
            cond = self._pose_inputs(b, s, pose_enc, pose_known, images)
        special = self._special_tokens(b, s)
        if cond is not None:
            enc, known = cond
            z0 = self.pose_embeddings[0](enc) * known
            special = torch.cat([special[:, :, :1] + self.camera_adapters[0](z0)[:, :, None], special[:, :, 1:]], 2)
        tokens = torch.cat([special.reshape(b * s, -1, c), patches], dim=1)  # [B*S, P, C]
        n_tok = tokens.shape[1]
        pos = token_positions(b * s, h, w, self.patch_start_idx, images.device)
        outputs = []
        for i, (frame_block, global_block) in enumerate(zip(self.frame_blocks, self.global_blocks)):
            tokens = self._run(frame_block, tokens, pos)
            if cond is not None:
                delta = self.camera_adapters[i + 1](self.pose_embeddings[i + 1](enc)) * known  # [B, S, C]
                tokens = torch.cat([tokens[:, :1] + delta.reshape(b * s, 1, c), tokens[:, 1:]], dim=1)
            frame_out = tokens.reshape(b, s, n_tok, c)
            tokens = self._run(global_block, tokens.reshape(b, s * n_tok, c), pos.reshape(b, s * n_tok, 2))
            global_out = tokens.reshape(b, s, n_tok, c)
            tokens = tokens.reshape(b * s, n_tok, c)
            if return_all or i == len(self.frame_blocks) - 1:
                outputs.append(torch.cat([frame_out, global_out], dim=-1))
        return outputs, self.patch_start_idx

    def _pose_inputs(
        self, b: int, s: int, pose_enc: torch.Tensor | None, pose_known: torch.Tensor | None, like: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(encodings [B, S, 9] with unknown frames zeroed, known [B, S, 1] float)."""
        if pose_enc is None:
            return like.new_zeros(b, s, self.cfg.pose_dim), like.new_zeros(b, s, 1)
        known = torch.ones(b, s, dtype=torch.bool, device=like.device) if pose_known is None else pose_known
        known = known.to(like.dtype)[..., None]
        return pose_enc.to(like.dtype) * known, known

    def _depth_tokens(
        self, b: int, s: int, height: int, width: int, depth: torch.Tensor | None, depth_known: torch.Tensor | None
    ) -> torch.Tensor:
        """[B, S, h*w, C] added to the patch tokens: embedded depth where known, the placeholder elsewhere."""
        n_patch = (height // self.cfg.patch_size) * (width // self.cfg.patch_size)
        placeholder = self.depth_placeholder.expand(b * s, n_patch, -1).reshape(b, s, n_patch, -1)
        if depth is None:
            return placeholder
        known = torch.ones(b, s, dtype=torch.bool, device=depth.device) if depth_known is None else depth_known
        d, valid = normalise_depth(depth, known)
        embedded = self.depth_patch_embed(torch.stack([d, valid], dim=2).reshape(b * s, 2, height, width))
        embedded = embedded.reshape(b, s, n_patch, -1)
        return torch.where(known[..., None, None], embedded, placeholder)
