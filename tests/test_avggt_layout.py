"""The VGGT-1B layout: built on the meta device (no memory, no weights), the model's
`aggregator.*` and `camera_head.*` keys and shapes equal a table written from
vggt_spec.md (sections 2.2, 2.3, 2.5, 3.1, 7, 8), so a downloaded VGGT-1B loads strictly."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from models.avggt.config import AVGGT_1B, VGGT_1B  # noqa: E402
from models.avggt.loading import NEW_KEY_PREFIXES, build  # noqa: E402

C = 1024  # VGGT-1B width
H2 = 2 * C  # camera-head width


def _vit_block(prefix: str, dim: int, qk_norm: bool) -> dict[str, tuple[int, ...]]:
    keys = {
        "norm1.weight": (dim,),
        "norm1.bias": (dim,),
        "attn.qkv.weight": (3 * dim, dim),
        "attn.qkv.bias": (3 * dim,),
        "attn.proj.weight": (dim, dim),
        "attn.proj.bias": (dim,),
        "ls1.gamma": (dim,),
        "norm2.weight": (dim,),
        "norm2.bias": (dim,),
        "mlp.fc1.weight": (4 * dim, dim),
        "mlp.fc1.bias": (4 * dim,),
        "mlp.fc2.weight": (dim, 4 * dim),
        "mlp.fc2.bias": (dim,),
        "ls2.gamma": (dim,),
    }
    if qk_norm:
        keys.update({f"attn.{n}_norm.{p}": (dim // 16,) for n in "qk" for p in ("weight", "bias")})
    return {prefix + k: v for k, v in keys.items()}


def spec_table() -> dict[str, tuple[int, ...]]:
    """VGGT-1B aggregator.* and camera_head.* as the spec lists them."""
    t: dict[str, tuple[int, ...]] = {
        "aggregator.camera_token": (1, 2, 1, C),
        "aggregator.register_token": (1, 2, 4, C),
    }
    pe = "aggregator.patch_embed."
    t.update(
        {
            pe + "cls_token": (1, 1, C),
            pe + "pos_embed": (1, 1370, C),
            pe + "register_tokens": (1, 4, C),
            pe + "mask_token": (1, C),
            pe + "patch_embed.proj.weight": (C, 3, 14, 14),
            pe + "patch_embed.proj.bias": (C,),
            pe + "norm.weight": (C,),
            pe + "norm.bias": (C,),
        }
    )
    for n in range(24):
        t.update(_vit_block(f"{pe}blocks.{n}.", C, qk_norm=False))
        t.update(_vit_block(f"aggregator.frame_blocks.{n}.", C, qk_norm=True))
        t.update(_vit_block(f"aggregator.global_blocks.{n}.", C, qk_norm=True))
    ch = "camera_head."
    for n in range(4):
        t.update(_vit_block(f"{ch}trunk.{n}.", H2, qk_norm=False))
    t.update(
        {
            ch + "token_norm.weight": (H2,),
            ch + "token_norm.bias": (H2,),
            ch + "trunk_norm.weight": (H2,),
            ch + "trunk_norm.bias": (H2,),
            ch + "empty_pose_tokens": (1, 1, 9),
            ch + "embed_pose.weight": (H2, 9),
            ch + "embed_pose.bias": (H2,),
            ch + "poseLN_modulation.1.weight": (3 * H2, H2),
            ch + "poseLN_modulation.1.bias": (3 * H2,),
            ch + "pose_branch.fc1.weight": (C, H2),
            ch + "pose_branch.fc1.bias": (C,),
            ch + "pose_branch.fc2.weight": (9, C),
            ch + "pose_branch.fc2.bias": (9,),
        }
    )
    return t


def spec_additions() -> dict[str, tuple[int, ...]]:
    """OmniVGGT conditioning (spec 7) and the authors' scale head (spec 8)."""
    t: dict[str, tuple[int, ...]] = {}
    for n in range(25):
        t.update(
            {
                f"aggregator.pose_embeddings.{n}.weight": (C, 9),
                f"aggregator.pose_embeddings.{n}.bias": (C,),
                f"aggregator.camera_adapters.{n}.weight": (C, C),
                f"aggregator.camera_adapters.{n}.bias": (C,),
            }
        )
    t.update(
        {
            "aggregator.depth_patch_embed.proj.weight": (C, 2, 14, 14),
            "aggregator.depth_patch_embed.proj.bias": (C,),
            "aggregator.depth_placeholder": (1, 1, C),
            "camera_head.empty_scale_tokens": (1, 1, 3),
            "camera_head.embed_scale.weight": (H2, 3),
            "camera_head.embed_scale.bias": (H2,),
            "camera_head.scale_branch.fc1.weight": (C, H2),
            "camera_head.scale_branch.fc1.bias": (C,),
            "camera_head.scale_branch.fc2.weight": (3, C),
            "camera_head.scale_branch.fc2.bias": (3,),
        }
    )
    return t


def _count(table: dict[str, tuple[int, ...]], prefix: str) -> tuple[int, int]:
    keys = [k for k in table if k.startswith(prefix)]
    return len(keys), sum(int(torch.Size(table[k]).numel()) for k in keys)


def _layout(cfg) -> dict[str, tuple[int, ...]]:
    model = build(cfg, "meta")
    assert all(p.is_meta for p in model.parameters())
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def test_spec_table_has_the_published_counts():
    table = spec_table()
    assert _count(table, "aggregator.") == (1210, 909_112_320)
    assert _count(table, "camera_head.") == (69, 216_174_610)
    assert sum(_count(spec_additions(), p)[1] for p in ("aggregator.", "camera_head.")) == 26_899_456 + 2_109_446


def test_vggt_1b_layout_matches_the_checkpoint_exactly():
    layout = _layout(VGGT_1B)
    table = spec_table()
    assert sorted(set(layout) - set(table)) == []  # nothing the checkpoint lacks
    assert sorted(set(table) - set(layout)) == []  # nothing the checkpoint has that we lack
    wrong = {k: (layout[k], table[k]) for k in table if layout[k] != table[k]}
    assert wrong == {}


def test_avggt_1b_is_vggt_1b_plus_the_conditioning_and_scale_keys():
    layout = _layout(AVGGT_1B)
    expected = spec_table() | spec_additions()
    assert layout == expected
    added = set(layout) - set(spec_table())
    assert all(k.startswith(NEW_KEY_PREFIXES) for k in added)
    assert sum(int(torch.Size(s).numel()) for s in layout.values()) == 1_154_295_832


def test_nonpersistent_normalisation_buffers_stay_out_of_the_state_dict():
    model = build(VGGT_1B, "meta")
    assert not any("_resnet" in k for k in model.state_dict())
    assert {n for n, _ in model.named_buffers()} == {"aggregator._resnet_mean", "aggregator._resnet_std"}
