import math

import numpy as np
import pytest
import torch
import trimesh
from render_helpers import kenney_local, kenney_names

from pipeline.geometry.camera import PinholeCamera
from pipeline.geometry.transforms import affine_from_rts, euler_zyx, quat_to_matrix, so3_exp
from pipeline.geometry.transforms import yaw_matrix as yaw_np
from pipeline.render import RayCaster, SoftPose, reference_cameras, soft_render, soft_samples
from pipeline.render import soft as soft_module
from pipeline.render.torch_rotations import quat_matrix, rotvec_matrix, yaw_matrix


def identity(B=1, dtype=torch.float32):
    return SoftPose(torch.zeros(B, 3, dtype=dtype), torch.zeros(B, 3, dtype=dtype))


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_silhouette_iou_against_ray_cast_masks_of_kenney_models():
    names = kenney_names()
    if not names:
        pytest.skip("no Kenney models available")
    cams = reference_cameras(128)
    worst = []
    with torch.no_grad():
        for name in names[::14]:
            caster = RayCaster(kenney_local(name))
            masks = np.stack([r.mask for r in caster.render_views(cams)])
            samples = soft_samples(caster.scene, 16384)
            soft = np.stack([soft_render(samples, identity(), c).silhouette[0].numpy() > 0.5 for c in cams])
            worst.append((iou(soft, masks), name))
    assert min(worst)[0] >= 0.9, sorted(worst)[:3]


def test_silhouette_and_depth_of_a_box_at_4k_samples():
    box = trimesh.creation.box([0.8, 0.5, 0.6])
    cam = PinholeCamera.look(20.0, -15.0, 40.0, 128, 128, position=(-0.9, -2.3, 0.7))
    ref = RayCaster(box).render(cam)
    out = soft_render(soft_samples(box, 4096), identity(), cam)
    sil = out.silhouette[0].detach().numpy()
    assert iou(sil > 0.5, ref.mask) > 0.95
    inner = (sil > 0.9) & ref.mask
    err = np.abs(out.depth[0].detach().numpy()[inner] - ref.depth[inner]) / ref.depth[inner]
    # The soft z-buffer lets a nearer face bleed ~2 sigma into a grazing neighbour
    # (the box's top and side faces here); elsewhere it is exact to the sampling.
    assert inner.sum() > 0.7 * ref.mask.sum()
    assert np.median(err) < 0.005 and np.mean(err < 0.01) > 0.8


def loss_fn(samples, cam, target):
    def f(pose):
        r = soft_render(samples, pose, cam)
        return ((r.silhouette - target) ** 2).sum() + ((r.depth - 2.6) ** 2 * r.silhouette).sum() + (r.color**2).sum()

    return f


@pytest.mark.parametrize("rotation", ["yaw", "full"])
def test_gradients_match_finite_differences(rotation):
    box = trimesh.creation.box([0.9, 0.5, 0.7])
    box.visual.face_colors = np.random.default_rng(1).integers(0, 256, (12, 4), dtype=np.uint8)
    samples = soft_samples(box, 4096, dtype=torch.float64)
    cam = PinholeCamera.look(10.0, -15.0, 45.0, 96, 96, position=(-0.6, -2.4, 0.8))
    target = torch.zeros(1, 96, 96, dtype=torch.float64)
    target[:, 25:70, 30:75] = 1.0
    f = loss_fn(samples, cam, target)
    params = {
        "translation": torch.tensor([[0.05, 0.1, -0.05]], dtype=torch.float64),
        "log_scale": torch.tensor([[0.1, -0.1, 0.05]], dtype=torch.float64),
    }
    params["yaw" if rotation == "yaw" else "rotvec"] = (
        torch.tensor([0.3], dtype=torch.float64)
        if rotation == "yaw"
        else torch.tensor([[0.2, -0.1, 0.3]], dtype=torch.float64)
    )
    leaves = {k: v.clone().requires_grad_(True) for k, v in params.items()}
    f(SoftPose(**leaves)).backward()
    eps = 1e-6
    for name, value in params.items():
        for i in range(value.numel()):
            plus, minus = value.clone(), value.clone()
            plus.view(-1)[i] += eps
            minus.view(-1)[i] -= eps
            fd = (f(SoftPose(**{**params, name: plus})) - f(SoftPose(**{**params, name: minus}))).item() / (2 * eps)
            g = leaves[name].grad.view(-1)[i].item()
            assert abs(g - fd) <= 0.05 * abs(fd) + 1e-6, (name, i, g, fd)


def test_window_buckets_equal_one_window_for_the_largest_kernel(monkeypatch):
    # Hypotheses from near (35-tap kernels) to far (5 taps), so the batch fills every
    # bucket of _WINDOWS; the reference is one window sized by the largest kernel.
    box = trimesh.creation.box([0.9, 0.5, 0.7])
    box.visual.face_colors = np.random.default_rng(2).integers(0, 256, (12, 4), dtype=np.uint8)
    samples = soft_samples(box, 128, dtype=torch.float64)
    cam = PinholeCamera.look(0.0, -10.0, 50.0, 48, 48, position=(0.0, -2.5, 0.5))
    t = torch.tensor([[0.0, 0.0, 0.0], [0.0, 1.0, 0.2], [0.0, -2.2, 0.5], [0.3, 6.0, 0.5]], dtype=torch.float64)
    ls = torch.tensor([[0.0, 0.0, 0.0], [0.2, -0.1, 0.0], [-1.5, -1.5, -1.5], [0.5, 0.5, 0.5]], dtype=torch.float64)
    yaw = torch.tensor([0.0, 0.7, -1.2, 2.0], dtype=torch.float64)

    def render_and_grads():
        leaves = [x.clone().requires_grad_(True) for x in (t, ls, yaw)]
        r = soft_render(samples, SoftPose(*leaves[:2], yaw=leaves[2]), cam)
        weights = torch.linspace(0.5, 1.5, 48, dtype=torch.float64)
        (r.silhouette * weights + r.depth * weights[:, None] + r.color.sum(-1)).sum().backward()
        return [r.silhouette, r.depth, r.color, r.coverage] + [x.grad for x in leaves]

    bucketed = render_and_grads()
    monkeypatch.setattr(soft_module, "_WINDOWS", ())
    single = render_and_grads()
    for a, b in zip(bucketed, single, strict=True):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-9)
    assert bucketed[0][0].max() > 0.9 and bucketed[0][3].max() > 0.9


def test_batched_hypotheses_equal_single_renders():
    box = trimesh.creation.box([0.9, 0.5, 0.7])
    samples = soft_samples(box, 2048)
    cam = PinholeCamera.look(0.0, -10.0, 50.0, 64, 48, position=(0.0, -2.5, 0.5))
    t = torch.tensor([[0.0, 0.0, 0.0], [0.2, 0.3, -0.1], [-0.3, -0.2, 0.1]])
    ls = torch.tensor([[0.0, 0.0, 0.0], [0.2, -0.1, 0.0], [-0.2, 0.1, 0.3]])
    yaw = torch.tensor([0.0, 0.7, -1.2])
    batch = soft_render(samples, SoftPose(t, ls, yaw=yaw), cam)
    for b in range(3):
        one = soft_render(samples, SoftPose(t[b : b + 1], ls[b : b + 1], yaw=yaw[b : b + 1]), cam)
        for field in ("silhouette", "depth", "color", "coverage"):
            assert torch.allclose(getattr(batch, field)[b], getattr(one, field)[0], atol=1e-5)
        assert one.silhouette.max() > 0.9


def test_pose_matches_the_object_transform_and_around():
    T = affine_from_rts(euler_zyx(0.4, 0.2, -0.1), np.array([0.3, -0.2, 1.0]), np.array([0.5, 1.2, 2.0]))
    pose = SoftPose.around(np.stack([T, T]), "full", dtype=torch.float64)
    assert pose.batch == 2 and len(pose.parameters()) == 3
    assert np.allclose(pose.matrix().detach().numpy(), T)
    # Rendering the samples moved by the pose equals rendering pre-moved samples.
    box = trimesh.creation.box([0.6, 0.4, 0.3])
    moved = box.copy()
    moved.apply_transform(T)
    cam = PinholeCamera.look(0.0, -20.0, 60.0, 48, 48, position=(0.3, -3.0, 2.0))
    a = soft_render(soft_samples(box, 3000, dtype=torch.float64), SoftPose.around(T, dtype=torch.float64), cam)
    s = soft_samples(box, 3000, dtype=torch.float64)
    b_pts = s.points @ torch.as_tensor(T[:3, :3]).T + torch.as_tensor(T[:3, 3])
    A_inv_t = torch.as_tensor(np.linalg.inv(T[:3, :3]).T)
    n = s.normals @ A_inv_t.T
    n = n / n.norm(dim=1, keepdim=True)
    area = s.areas * torch.as_tensor(abs(np.linalg.det(T[:3, :3]))) * (s.normals @ A_inv_t.T).norm(dim=1)
    pre = type(s)(b_pts, n, s.colors, area)
    b = soft_render(pre, identity(dtype=torch.float64), cam)
    assert torch.allclose(a.silhouette, b.silhouette, atol=1e-8) and torch.allclose(a.color, b.color, atol=1e-8)
    with pytest.raises(ValueError, match="either yaw"):
        SoftPose(torch.zeros(1, 3), torch.zeros(1, 3), yaw=torch.zeros(1), rotvec=torch.zeros(1, 3))
    with pytest.raises(ValueError, match="shape"):
        SoftPose(torch.zeros(2, 3), torch.zeros(1, 3))


def test_torch_rotations_match_the_geometry_core():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    assert np.allclose(quat_matrix(torch.as_tensor(q)).numpy(), quat_to_matrix(q))
    w = rng.normal(size=(5, 3))
    assert np.allclose(rotvec_matrix(torch.as_tensor(w)).numpy(), np.stack([so3_exp(x) for x in w]))
    assert np.allclose(rotvec_matrix(torch.zeros(1, 3, dtype=torch.float64)).numpy(), np.eye(3))
    assert np.allclose(yaw_matrix(torch.tensor([0.7], dtype=torch.float64)).numpy()[0], yaw_np(0.7))
    g = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    rotvec_matrix(g).sum().backward()
    assert torch.isfinite(g.grad).all()


def test_surface_samples_are_area_uniform():
    box = trimesh.creation.box([2.0, 1.0, 0.5])
    s = soft_samples(box, 7000, seed=3)
    pts = s.points.numpy()
    assert np.allclose(s.areas.sum().item(), box.area)
    # share of samples on each face pair equals its area share
    for axis, area in ((0, 2 * 1.0 * 0.5), (1, 2 * 2.0 * 0.5), (2, 2 * 2.0 * 1.0)):
        on = np.isclose(np.abs(pts[:, axis]), box.extents[axis] / 2).mean()
        assert on == pytest.approx(area / box.area, abs=2e-3)
    assert np.allclose(np.linalg.norm(s.normals.numpy(), axis=1), 1.0)
    assert math.isclose(
        float(soft_samples(box, 10, seed=3).points[0, 0]), float(soft_samples(box, 10, seed=3).points[0, 0])
    )
