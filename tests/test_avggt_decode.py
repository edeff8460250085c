"""Pose encoding and decoding: a known T gives the encodings a perfect network would
output, and decoding those recovers T exactly (conventions section 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.avggt.decode import condition_encodings, decode_transform, render_scale, target_encodings  # noqa: E402
from models.avggt.pose_encoding import camera_fov, decode_c2w, encode, invert_rigid, matrix_to_quat, quat_to_matrix  # noqa: E402
from pipeline.geometry.camera import PinholeCamera  # noqa: E402
from pipeline.render.reference import reference_cameras  # noqa: E402


def _random_rotations(n, seed=0):
    q = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return quat_to_matrix(q)


def test_quaternions_round_trip_including_half_turns():
    R = torch.cat(
        [
            _random_rotations(64),
            torch.diag_embed(torch.tensor([[1.0, -1, -1], [-1, 1, -1], [-1, -1, 1], [1, 1, 1]], dtype=torch.float64)),
        ]
    )
    q = matrix_to_quat(R)
    assert torch.allclose(q.norm(dim=-1), torch.ones(len(q), dtype=torch.float64))
    assert (q[:, 3] >= 0).all()
    assert torch.allclose(quat_to_matrix(q), R, atol=1e-12)
    assert torch.allclose(quat_to_matrix(3.7 * q), R, atol=1e-12)  # an un-normalised prediction is a rotation
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(len(R), 3, 3), atol=1e-12)


def test_encoding_round_trip_and_fov():
    c2w = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
    c2w[:, :3, :3] = _random_rotations(5, seed=1)
    c2w[:, :3, 3] = torch.randn(5, 3, dtype=torch.float64)
    fov = torch.full((5, 2), 0.7, dtype=torch.float64)
    enc = encode(invert_rigid(c2w), fov)
    assert enc.shape == (5, 9)
    assert torch.allclose(decode_c2w(enc), c2w, atol=1e-12)
    cam = PinholeCamera.look(0.0, 0.0, 40.0, 64, 48)
    fov_h, fov_w = camera_fov(cam.K, cam.width, cam.height)
    assert fov_w == pytest.approx(math.radians(40.0))
    assert fov_h == pytest.approx(2 * math.atan(24 / cam.K[1, 1]))


def _scene(n_objects=4, seed=0):
    """Known transforms T = [R | t] diag(S) and, for each, the crop camera of the pipeline
    looking at the object from the panorama centre, and the reference cameras."""
    rng = np.random.default_rng(seed)
    Ts, crops = [], []
    for i in range(n_objects):
        yaw = rng.uniform(-math.pi, math.pi)
        R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        if i % 2:  # a general rotation too, not only the upright prior's yaw
            R = quat_to_matrix(torch.tensor(rng.normal(size=4))).numpy()
        lon, dist = rng.uniform(-180, 180), rng.uniform(1.5, 5.0)
        centre = dist * np.array([math.sin(math.radians(lon)), math.cos(math.radians(lon)), 0.0])
        centre[2] = rng.uniform(-1.4, 0.5)
        S = rng.uniform(0.3, 2.5, size=3)
        T = np.eye(4)
        T[:3, :3] = R @ np.diag(S)
        T[:3, 3] = centre
        lat = math.degrees(math.atan2(centre[2], math.hypot(centre[0], centre[1])))
        crops.append(PinholeCamera.look(lon, lat, 55.0, 56, 56))
        Ts.append(T)
    refs = reference_cameras(56)
    as_t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    crop_c2w = as_t([c.c2w for c in crops])
    crop_fov = as_t([camera_fov(c.K, c.width, c.height) for c in crops])
    render_c2w = as_t([[c.c2w for c in refs]] * n_objects)
    render_fov = as_t([[camera_fov(c.K, c.width, c.height) for c in refs]] * n_objects)
    return as_t(Ts), crop_c2w, crop_fov, render_c2w, render_fov


def test_true_encodings_decode_to_the_known_transform():
    T, crop_c2w, crop_fov, render_c2w, render_fov = _scene()
    poses, S = target_encodings(T, crop_c2w, crop_fov, render_c2w, render_fov)
    assert poses.shape == (4, 5, 9) and S.shape == (4, 3)
    # Frame 0 (the crop) is the network frame's origin, VGGT's convention.
    assert torch.allclose(poses[:, 0, :7], torch.tensor([0, 0, 0, 0, 0, 0, 1.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(poses[:, :, 7:], torch.cat([crop_fov[:, None], render_fov], 1))
    assert torch.allclose(decode_transform(poses, S, crop_c2w, render_c2w), T, atol=1e-10)


def test_the_crop_camera_sees_the_asset_where_the_chained_pose_says():
    """Independent of the chaining algebra: a local point x lands in the crop at the pixel
    of T x, and the chained local crop pose P_0^L sees diag(S) x at the same pixel."""
    T, crop_c2w, crop_fov, render_c2w, render_fov = _scene(seed=3)
    poses, S = target_encodings(T, crop_c2w, crop_fov, render_c2w, render_fov)
    q = decode_c2w(poses[:, :2])
    q[..., :3, 3] *= render_scale(render_c2w)[:, None, None]
    crop_local = render_c2w[:, 0] @ invert_rigid(q[:, 1]) @ q[:, 0]
    x = torch.tensor([[0.3, -0.2, 0.4, 1.0], [-0.5, 0.5, -0.5, 1.0]], dtype=torch.float64).T
    in_cam_world = invert_rigid(crop_c2w) @ T @ x
    scaled = torch.cat([S[:, :, None] * x[:3], x[3:].expand(len(S), 1, 2)], dim=1)
    in_cam_local = invert_rigid(crop_local) @ scaled
    pix = lambda p: p[:, :2] / p[:, 2:3]  # noqa: E731
    assert torch.allclose(pix(in_cam_world), pix(in_cam_local), atol=1e-10)
    assert (in_cam_world[:, 2] > 0).all()  # the object is in front of its crop camera


def test_decoding_ignores_a_rigid_motion_common_to_all_predicted_poses():
    T, crop_c2w, crop_fov, render_c2w, render_fov = _scene(seed=5)
    poses, S = target_encodings(T, crop_c2w, crop_fov, render_c2w, render_fov)
    G = torch.eye(4, dtype=torch.float64)
    G[:3, :3] = _random_rotations(1, seed=9)[0]
    G[:3, 3] = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    moved = G @ decode_c2w(poses)  # the network's frame need not be exactly the crop's
    moved_enc = encode(invert_rigid(moved), poses[..., 7:])
    assert torch.allclose(decode_transform(moved_enc, S, crop_c2w, render_c2w), T, atol=1e-10)
    wrong = poses.clone()
    wrong[:, 0, 0] += 0.1  # a wrong crop pose moves the object
    assert not torch.allclose(decode_transform(wrong, S, crop_c2w, render_c2w), T, atol=1e-3)


def test_conditioning_encodes_the_crop_as_identity_and_renders_relative_to_the_first():
    _, _, crop_fov, render_c2w, render_fov = _scene()
    cond = condition_encodings(crop_fov, render_c2w, render_fov)
    assert cond.shape == (4, 5, 9)
    ident = torch.tensor([0, 0, 0, 0, 0, 0, 1.0], dtype=torch.float64)
    assert torch.allclose(cond[:, 0, :7], ident) and torch.allclose(cond[:, 1, :7], ident, atol=1e-12)
    # Renders 2..V sit at mean distance 1 from render 1 after normalisation.
    centres = decode_c2w(cond[:, 2:])[..., :3, 3]
    assert torch.allclose(centres.norm(dim=-1).mean(-1), torch.ones(4, dtype=torch.float64))
    # The reference rig: azimuth 180 is opposite azimuth 0, twice as far as the neighbours (chords of one circle).
    d = centres.norm(dim=-1)[0]
    assert d[1] / d[0] == pytest.approx(math.sqrt(2))
