"""Registration of two panoramas without poses: the solvers on exact bearings and the
robust pipeline on noisy matches with outliers (a rendered pair: test_multiview_views)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.errors import Pano3DError
from pipeline.multiview.epipolar import (
    cheiral_pose,
    decompose_essential,
    eight_point,
    epipolar_errors,
    essential_from_pose,
    upright_linear,
    upright_three_point,
    yaw_rotation,
)
from pipeline.multiview.register import floor_point_scales, floor_scale, register_bearings, scale_modes


def _bearings(points: np.ndarray, R: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points (view 0's frame) -> unit bearings in view 0 and in view 1 (pose R, c)."""
    b0 = points / np.linalg.norm(points, axis=1, keepdims=True)
    q = (points - c) @ R
    return b0, q / np.linalg.norm(q, axis=1, keepdims=True)


def _room_points(rng: np.random.Generator, n: int, h0: float) -> np.ndarray:
    """Points on a 6 x 5 m room's floor (half of them) and walls, camera 0 at the origin."""
    floor = np.column_stack([rng.uniform(-3, 3, n // 2), rng.uniform(-2.5, 2.5, n // 2), np.full(n // 2, -h0)])
    k = n - n // 2
    side = rng.integers(0, 4, k)
    x = np.where(side == 0, -3.0, np.where(side == 1, 3.0, rng.uniform(-3, 3, k)))
    y = np.where(side == 2, -2.5, np.where(side == 3, 2.5, rng.uniform(-2.5, 2.5, k)))
    return np.vstack([floor, np.column_stack([x, y, rng.uniform(-h0, 1.2, k)])])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_solvers_recover_exact_poses(seed):
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-math.pi, math.pi)
    c = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-0.3, 0.3)])
    R = yaw_rotation(yaw)
    b0, b1 = _bearings(rng.permutation(_room_points(rng, 40, 1.5)), R, c)  # floor and walls mixed: not planar
    assert epipolar_errors(essential_from_pose(R, c), b0, b1).max() < 1e-12
    unit = c / np.linalg.norm(c)
    # minimal 3-match solver: one of its roots is the pose
    sols = upright_three_point(b0[:3], b1[:3])
    assert any(abs(math.remainder(y - yaw, 2 * math.pi)) < 1e-8 and abs(abs(u @ unit) - 1) < 1e-8 for y, u in sols)
    # linear 5-match solver, sign by cheirality
    y5, u5 = upright_linear(b0[:5], b1[:5])
    Rc, uc = cheiral_pose([(yaw_rotation(y5), u5), (yaw_rotation(y5), -u5)], b0, b1)
    assert np.allclose(Rc, R, atol=1e-8) and np.allclose(uc, unit, atol=1e-8)
    # general 8-point with its four-fold decomposition
    R8, u8 = cheiral_pose(decompose_essential(eight_point(b0, b1)), b0, b1)
    assert np.allclose(R8, R, atol=1e-8) and np.allclose(u8, unit, atol=1e-8)


def test_register_bearings_with_noise_and_outliers():
    rng = np.random.default_rng(7)
    h0, h1 = 1.55, 1.45
    R = yaw_rotation(2.2)
    c = np.array([1.7, -0.9, h1 - h0])
    b0, b1 = _bearings(_room_points(rng, 600, h0), R, c)
    noise = math.radians(0.03)
    b1 = b1 + rng.normal(0, noise, b1.shape)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    out = rng.random(len(b0)) < 0.4  # 40 % wrong matches
    b1[out] = rng.normal(size=(out.sum(), 3))
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    reg = register_bearings(b0, b1, h0, h1, width=1024)
    assert abs(math.degrees(math.remainder(math.atan2(reg.c2w[1, 0], reg.c2w[0, 0]) - 2.2, 2 * math.pi))) < 0.1
    assert np.linalg.norm(reg.c2w[:3, 3] - c) < 0.02
    assert reg.inliers <= int((~out).sum()) + 5 and reg.inliers > 0.8 * (~out).sum()
    assert reg.floor_points >= 100 and reg.confidence == 1.0
    assert reg.tilt_deg < 1.0 and not reg.warnings


def test_an_unknown_second_height_follows_from_the_level_pose():
    """Only h0 given: view 1's height is h0 + the pose's z, not assumed equal to h0 (which
    would scale the baseline and the floor view 1 sees by the wrong factor)."""
    rng = np.random.default_rng(11)
    h0, h1 = 1.62, 1.41
    R = yaw_rotation(-0.7)
    c = np.array([1.3, 1.1, h1 - h0])
    b0, b1 = _bearings(_room_points(rng, 600, h0), R, c)
    b1 = b1 + rng.normal(0, math.radians(0.03), b1.shape)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    reg = register_bearings(b0, b1, h0, None, width=1024)
    assert np.linalg.norm(reg.c2w[:3, 3] - c) < 0.02
    assert h0 + reg.c2w[2, 3] == pytest.approx(h1, abs=0.01)
    assert reg.floor_points >= 100


def test_unrelated_views_are_refused_with_how_to_give_poses():
    rng = np.random.default_rng(3)
    b0, b1 = rng.normal(size=(300, 3)), rng.normal(size=(300, 3))
    b0 /= np.linalg.norm(b0, axis=1, keepdims=True)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    with pytest.raises(Pano3DError, match="poses.json"):
        register_bearings(b0, b1, 1.5, 1.5, width=1024)


def test_matches_do_not_depend_on_what_ran_before():
    """The approximate matcher's kd-trees draw from OpenCV's per-thread RNG; whatever
    advanced it before (here cv2.randu, in a worker an earlier job) must not change the
    matches of the same features."""
    import cv2

    from pipeline.multiview.features import Features, match_features

    rng = np.random.default_rng(1)
    n = 3000
    # Descriptors close enough that an approximate search misses some nearest neighbours.
    d = rng.random((n, 128)).astype(np.float32)
    b = rng.normal(size=(n, 3))
    f0 = Features(b / np.linalg.norm(b, axis=1, keepdims=True), d)
    f1 = Features(f0.bearings, (d + 0.4 * rng.random((n, 128))).astype(np.float32))
    first = match_features(f0, f1, 0.95)
    cv2.randu(np.zeros((64, 64), np.float32), 0.0, 1.0)
    again = match_features(f0, f1, 0.95)
    assert len(first[0]) > 100
    assert np.array_equal(first[0], again[0]) and np.array_equal(first[1], again[1])


def test_a_periodic_floor_gives_the_sweep_more_than_one_scale_to_try():
    """Tiles along the baseline match one period off: such a match still lies on its
    epipolar line, so it triangulates on the same ray of view 0 at another depth, and
    many of them agree on one wrong scale (here twice the depth: half the scale, below
    the floor's, more of them than the floor's own). The floor's lowest mode is then
    that alias; the true scale must still be among the modes the sweep searches."""
    rng = np.random.default_rng(5)
    h0, h1 = 1.5, 1.5
    R = yaw_rotation(0.8)
    c = np.array([1.8, 0.6, 0.0])
    s = float(np.linalg.norm(c))
    floor = np.column_stack([rng.uniform(-3, 3, 300), rng.uniform(-2.5, 2.5, 300), np.full(300, -h0)])
    alias = floor.copy()
    alias[:180] *= 2.0  # 60 %: the match in view 1 sees the point twice as far along view 0's ray
    b0 = floor / np.linalg.norm(floor, axis=1, keepdims=True)
    q = (alias - c) @ R
    b1 = q / np.linalg.norm(q, axis=1, keepdims=True)
    ls = floor_point_scales(R, c / s, b0, b1, h0, h1)
    lowest, n = floor_scale(ls)
    assert lowest == pytest.approx(s / 2, rel=0.01) and n > 60
    modes = scale_modes(ls, 12)
    assert len(modes) == 2 and modes[0][0] == pytest.approx(s / 2, rel=0.01)
    assert modes[1][0] == pytest.approx(s, rel=0.01) and modes[1][1] >= 12
    assert scale_modes(ls, 1000) == []
