"""Tiny random A-VGGT configurations: forward shapes, the parts' defining properties
(RoPE, first-frame tokens, zero-initialised conditioning and scale, adaLN feedback)."""

from __future__ import annotations

from dataclasses import replace

import pytest

torch = pytest.importorskip("torch")

from models.avggt.config import TINY, AVGGTConfig  # noqa: E402
from models.avggt.layers import Rope2D  # noqa: E402
from models.avggt.loading import build  # noqa: E402


def _inputs(b=2, s=5, size=56, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(b, s, 3, size, size, generator=g)
    poses = torch.randn(b, s, 9, generator=g)
    depth = torch.rand(b, s, size, size, generator=g) + 0.5
    return images, poses, depth


def _perturb(model, std=0.2, seed=1):
    """Random values everywhere (zero-initialised adapters, LayerScales and tokens included)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * std)
    return model


def test_forward_shapes_every_iteration():
    torch.manual_seed(0)
    model = build(TINY).eval()
    images, poses, depth = _inputs()
    out = model(images, poses, torch.ones(2, 5, dtype=torch.bool), depth, torch.ones(2, 5, dtype=torch.bool))
    assert len(out.pose_list) == TINY.head_iterations == len(out.scale_list)
    assert all(p.shape == (2, 5, 9) for p in out.pose_list)
    assert all(s.shape == (2, 5, 3) for s in out.scale_list)
    assert out.scale.shape == (2, 3)
    tokens, start = model.aggregator(images, return_all=True)
    assert start == 1 + TINY.num_register_tokens
    assert len(tokens) == TINY.depth
    assert tokens[0].shape == (2, 5, start + 16, 2 * TINY.embed_dim)


def test_dinov2_patch_embedding_on_a_non_square_grid():
    cfg = replace(
        TINY, patch_embed="dinov2", dino_depth=1, dino_heads=2, dino_grid=4, conditioning=False, scale_head=False
    )
    torch.manual_seed(0)
    model = build(cfg).eval()
    images = torch.rand(1, 2, 3, 42, 56)
    tokens, start = model.aggregator(images)
    assert tokens[-1].shape == (1, 2, start + 3 * 4, 2 * cfg.embed_dim)
    pe = model.aggregator.patch_embed
    assert torch.equal(pe._positions(4, 4, torch.float32), pe.pos_embed)  # the stored grid passes unchanged
    assert pe._positions(3, 4, torch.float32).shape == (1, 1 + 12, cfg.embed_dim)
    assert model(images).poses.shape == (1, 2, 9)


def test_rope_scores_depend_on_relative_position_only_and_zero_is_identity():
    rope = Rope2D(100.0)
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(1, 2, 1, 16, generator=g), torch.randn(1, 2, 1, 16, generator=g)

    def score(pq, pk):
        return (rope(q, torch.tensor([[pq]])) * rope(k, torch.tensor([[pk]]))).sum(-1)

    assert torch.allclose(score((3, 5), (1, 2)), score((7, 9), (5, 6)), atol=1e-5)
    assert not torch.allclose(score((3, 5), (1, 2)), score((3, 5), (2, 1)), atol=1e-3)
    assert torch.allclose(rope(q, torch.zeros(1, 1, 2, dtype=torch.long)), q)


def test_frame_zero_alone_uses_slot_zero_of_the_special_tokens():
    torch.manual_seed(0)
    model = _perturb(build(replace(TINY, conditioning=False, scale_head=False)))
    images = torch.rand(1, 1, 3, 56, 56)
    model(images).poses.sum().backward()
    agg = model.aggregator
    assert agg.camera_token.grad[:, 0].abs().sum() > 0
    assert agg.camera_token.grad[:, 1].abs().sum() == 0 and agg.register_token.grad[:, 1].abs().sum() == 0
    model.zero_grad()
    model(torch.rand(1, 3, 3, 56, 56)).poses.sum().backward()
    assert agg.camera_token.grad[:, 1].abs().sum() > 0


def test_at_initialisation_pose_conditioning_is_silent_and_scale_is_one():
    torch.manual_seed(0)
    model = build(TINY).eval()
    images, poses, depth = _inputs()
    known = torch.ones(2, 5, dtype=torch.bool)
    with torch.no_grad():
        a = model(images, poses, known, depth, known)
        b = model(images, 3 * poses, known, depth, known)
    assert torch.equal(a.poses, b.poses)  # zero adapters
    assert all(torch.equal(s, torch.ones_like(s)) for s in a.scale_list)  # zero scale paths
    _perturb(model)
    with torch.no_grad():
        c = model(images, poses, known, depth, known)
        d = model(images, 3 * poses, known, depth, known)
        e = model(images, poses, known, depth, torch.zeros(2, 5, dtype=torch.bool))
    assert not torch.allclose(c.poses, d.poses)  # trained adapters read the cameras
    assert not torch.allclose(c.poses, e.poses)  # and the depth
    assert not torch.allclose(c.scale, torch.ones_like(c.scale))


def test_unknown_cameras_and_depth_do_not_read_their_values():
    torch.manual_seed(0)
    model = _perturb(build(TINY)).eval()
    images, poses, depth = _inputs()
    unknown = torch.zeros(2, 5, dtype=torch.bool)
    with torch.no_grad():
        a = model(images, poses, unknown, depth, unknown)
        b = model(images, -poses, unknown, 2 * depth + 1, unknown)
        c = model(images)
    assert torch.allclose(a.poses, b.poses) and torch.allclose(a.poses, c.poses, atol=1e-6)


def test_each_refinement_step_extends_the_previous_ones():
    torch.manual_seed(0)
    model = _perturb(build(TINY)).eval()
    one = build(replace(TINY, head_iterations=1)).eval()
    one.load_state_dict(model.state_dict())
    images = torch.rand(1, 3, 3, 56, 56)
    with torch.no_grad():
        out, first = model(images), one(images)
    assert torch.allclose(out.pose_list[0], first.poses, atol=1e-6)
    assert not torch.allclose(out.pose_list[0], out.pose_list[1], atol=1e-4)  # the estimate is fed back


def test_invalid_configurations_are_explained():
    with pytest.raises(ValueError, match="multiple of patch_size"):
        AVGGTConfig(img_size=50)
    with pytest.raises(ValueError, match="multiple of 4"):
        AVGGTConfig(embed_dim=30, num_heads=5)
    with pytest.raises(ValueError, match="unknown A-VGGT configuration field"):
        AVGGTConfig.from_dict({"width": 3})
    model = build(TINY)
    with pytest.raises(ValueError, match="multiple of the patch size"):
        model(torch.rand(1, 2, 3, 50, 56))


def test_activation_checkpointing_gives_the_same_gradients():
    torch.manual_seed(0)
    model = _perturb(build(TINY))
    images, poses, depth = _inputs(b=1, s=3)

    def grads(flag):
        model.zero_grad()
        model.aggregator.gradient_checkpointing = flag
        model(images, poses, None, depth, None).poses.square().sum().backward()
        return [p.grad.clone() for p in model.parameters() if p.grad is not None]

    plain, checkpointed = grads(False), grads(True)
    assert len(plain) == len(checkpointed) > 0
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(plain, checkpointed))
