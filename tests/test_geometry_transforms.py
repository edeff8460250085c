import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.geometry import transforms as X
from pipeline.geometry.camera import PinholeCamera

angles = st.floats(-math.pi, math.pi)


def random_rotation(rng):
    q = rng.normal(size=4)
    return X.quat_to_matrix(q / np.linalg.norm(q))


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_quaternion_round_trip(seed):
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and abs(np.linalg.det(R) - 1) < 1e-12
    q = X.matrix_to_quat(R)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    assert np.allclose(X.quat_to_matrix(q), R, atol=1e-10)


def test_quaternion_conventions_and_batch():
    # 90 deg about z: (w, x, y, z) = (cos 45, 0, 0, sin 45)
    q = np.array([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    assert np.allclose(X.quat_to_matrix(q), X.yaw_matrix(math.pi / 2))
    rng = np.random.default_rng(1)
    Rs = np.stack([random_rotation(rng) for _ in range(100)] + [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1])])
    assert np.allclose(X.quat_to_matrix(X.matrix_to_quat(Rs)), Rs, atol=1e-10)
    a, b = X.matrix_to_quat(Rs[0]), X.matrix_to_quat(Rs[1])
    assert np.allclose(X.quat_to_matrix(X.quat_multiply(a, b)), Rs[0] @ Rs[1], atol=1e-10)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_affine_round_trip(seed):
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    t = rng.normal(size=3)
    s = rng.uniform(0.3, 3, 3)
    T = X.affine_from_rts(R, t, s)
    # the scale acts on local axes first: T p = R (s * p) + t
    p = rng.normal(size=3)
    assert np.allclose(X.transform_points(T, p[None])[0], R @ (s * p) + t)
    R2, t2, s2 = X.decompose_affine(T)
    assert np.allclose(R2, R, atol=1e-10) and np.allclose(t2, t) and np.allclose(s2, s)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_se3_inverse_log_exp(seed):
    rng = np.random.default_rng(seed)
    xi = np.concatenate([rng.normal(size=3), rng.normal(size=3) * rng.uniform(0, 1)])
    xi[3:] *= min(1.0, 3.0 / max(np.linalg.norm(xi[3:]), 1e-9))  # keep the angle below pi
    P = X.se3_exp(xi)
    assert np.allclose(P @ X.se3_inverse(P), np.eye(4), atol=1e-12)
    assert np.allclose(X.se3_log(P), xi, atol=1e-8)


def test_so3_log_near_pi():
    R = X.so3_exp(np.array([0.0, 0.0, math.pi - 1e-9]))
    assert np.allclose(X.so3_exp(X.so3_log(R)), R, atol=1e-6)
    R = np.diag([-1.0, -1.0, 1.0])
    assert np.allclose(X.so3_exp(X.so3_log(R)), R, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10**6))
def test_pose_chaining_recovers_T(seed):
    rng = np.random.default_rng(seed)
    # ground-truth object transform: random yaw-pitch-roll, translation, anisotropic scale
    R = X.euler_zyx(*rng.uniform(-math.pi, math.pi, 3))
    t = rng.uniform(-4, 4, 3)
    S = rng.uniform(0.3, 3.0, 3)
    T = X.affine_from_rts(R, t, S)
    # crop camera in the world, looking at the object from the panorama centre
    crop = PinholeCamera.look(rng.uniform(-180, 180), rng.uniform(-40, 40), 60, 518)
    P0_world = crop.c2w
    # reference camera 1 (conventions section 4) in the scaled local frame
    ref = PinholeCamera.look(
        0.0, -20.0, 40.0, 518, position=-2.6 * np.array([0.0, math.cos(math.radians(-20)), math.sin(math.radians(-20))])
    )
    P1_local = ref.c2w
    rigid = X.affine_from_rts(R, t, 1.0)
    P0_local = X.se3_inverse(rigid) @ P0_world
    # oracle network: the same poses expressed in an arbitrary rigid network frame G
    G = X.se3_exp(np.concatenate([rng.normal(size=3), rng.uniform(-1, 1, 3)]))
    P_pred = np.stack([G @ P0_local, G @ P1_local])
    T_rec = X.local_to_world(P1_local, P_pred, P0_world, S)
    assert np.allclose(T_rec, T, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(yaw=angles, seed=st.integers(0, 1000))
def test_upright_projection(yaw, seed):
    rng = np.random.default_rng(seed)
    T = X.affine_from_rts(X.yaw_matrix(yaw), rng.normal(size=3), rng.uniform(0.3, 3, 3))
    assert np.allclose(X.upright(T), T, atol=1e-10)
    # a small tilt is removed, yaw, translation and scale kept
    tilted = X.affine_from_rts(X.euler_zyx(yaw, 0.1, -0.05), T[:3, 3], X.decompose_affine(T)[2])
    U = X.upright(tilted)
    R, t, s = X.decompose_affine(U)
    assert np.allclose(R[2], [0, 0, 1], atol=1e-12)
    assert abs((X.yaw_of(R) - yaw + math.pi) % (2 * math.pi) - math.pi) < 0.01
    assert np.allclose(t, T[:3, 3]) and np.allclose(s, X.decompose_affine(T)[2])
