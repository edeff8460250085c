"""Size and options of an Alignment-VGGT model.

The defaults are the paper's model at VGGT-1B size (vggt_spec.md sections 1, 7, 8):
VGGT-1B's aggregator and camera head plus the OmniVGGT-style camera / depth
conditioning and the anisotropic scale head. `VGGT_1B` is the plain published layout
(no conditioning, no scale head), whose `aggregator.*` / `camera_head.*` keys a VGGT-1B
checkpoint fills exactly.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal


@dataclass(frozen=True)
class AVGGTConfig:
    img_size: int = 518  # network input side (square views), a multiple of patch_size
    patch_size: int = 14
    embed_dim: int = 1024  # aggregator width C; the camera head works on 2C
    depth: int = 24  # alternating pairs (frame block i, global block i)
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4  # aggregator registers per frame (slot 0 frame 0, slot 1 the others)
    patch_embed: Literal["dinov2", "conv"] = "dinov2"
    dino_depth: int = 24  # DINOv2 blocks (patch_embed="dinov2" only)
    dino_heads: int = 16
    dino_registers: int = 4
    dino_grid: int = 37  # side of DINO's stored position-embedding grid (518 / 14)
    head_depth: int = 4  # camera-head trunk blocks
    head_heads: int = 16
    head_iterations: int = 4  # adaLN refinement steps
    rope_base: float = 100.0
    conditioning: bool = True  # known cameras and depth injected (OmniVGGT style)
    scale_head: bool = True  # anisotropic scale (sx, sy, sz) beside the pose encoding

    def __post_init__(self):
        problems = []
        if self.img_size % self.patch_size:
            problems.append(f"img_size {self.img_size} is not a multiple of patch_size {self.patch_size}")
        if self.embed_dim % self.num_heads or (self.embed_dim // self.num_heads) % 4:
            problems.append(
                f"embed_dim {self.embed_dim} / num_heads {self.num_heads} must be a multiple of 4 "
                "(2-D RoPE splits each head in two rotate-half parts)"
            )
        if (2 * self.embed_dim) % self.head_heads:
            problems.append(f"camera-head width {2 * self.embed_dim} is not divisible by head_heads {self.head_heads}")
        if self.patch_embed == "dinov2" and self.embed_dim % self.dino_heads:
            problems.append(f"embed_dim {self.embed_dim} is not divisible by dino_heads {self.dino_heads}")
        if self.patch_embed not in ("dinov2", "conv"):
            problems.append(f"patch_embed must be 'dinov2' or 'conv', not {self.patch_embed!r}")
        if min(self.depth, self.head_depth, self.head_iterations) < 1:
            problems.append("depth, head_depth and head_iterations must be >= 1")
        if problems:
            raise ValueError("invalid A-VGGT configuration: " + "; ".join(problems))

    @property
    def pose_dim(self) -> int:
        return 9

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> AVGGTConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown A-VGGT configuration field(s): {', '.join(unknown)}")
        return cls(**data)


#: The paper's model at VGGT-1B size (1,154,295,832 parameters).
AVGGT_1B = AVGGTConfig()
#: VGGT-1B's aggregator + camera head exactly (1,125,286,930 parameters).
VGGT_1B = replace(AVGGT_1B, conditioning=False, scale_head=False)
#: A model that trains on a CPU (conv patch embedding, 4 + 4 blocks, 224-px views).
SMALL = AVGGTConfig(
    img_size=224, embed_dim=192, depth=4, num_heads=4, patch_embed="conv", head_depth=2, head_heads=4, head_iterations=4
)
#: Trained on one loaded CPU thread in about 40 minutes (docs/avggt.md): 112-px views
#: (8 x 8 patches), width 128, 4 + 4 blocks; 3.7 M parameters, about 1 s per step of 4.
CPU = AVGGTConfig(
    img_size=112, embed_dim=128, depth=4, num_heads=4, patch_embed="conv", head_depth=2, head_heads=4, head_iterations=4
)
#: For tests: seconds to build and run.
TINY = AVGGTConfig(
    img_size=56, embed_dim=32, depth=2, num_heads=2, patch_embed="conv", head_depth=1, head_heads=2, head_iterations=2
)

PRESETS: dict[str, AVGGTConfig] = {"avggt-1b": AVGGT_1B, "vggt-1b": VGGT_1B, "small": SMALL, "cpu": CPU, "tiny": TINY}
