"""Benchmark metrics (conventions section 8) against hand-computed values."""

import math

import numpy as np
import pytest
import trimesh

from pipeline.errors import Pano3DError
from pipeline.eval.metrics import N_POINTS, chamfer_distance, f_score, mean_over_scenes, object_metrics, scene_metrics
from pipeline.geometry.boxes import (
    OrientedBox,
    box_iou,
    oriented_box_from_points,
    oriented_box_of_mesh,
    yaw_of_transform,
)
from pipeline.geometry.surface import sample_surface


def unit_box(x=0.0, y=0.0, z=0.0, yaw=0.0):
    return OrientedBox((x, y, z), (1.0, 1.0, 1.0), yaw)


def test_identical_sets_give_cd_0_and_f_1():
    X = sample_surface(trimesh.creation.icosphere(), 2000, seed=3).points
    assert chamfer_distance(X, X) == 0.0
    assert f_score(X, X) == (1.0, 1.0, 1.0)


def test_identical_boxes_iou_1():
    b = OrientedBox((0.3, -1.0, 0.2), (1.2, 0.4, 0.9), 0.7)
    assert box_iou(b, b) == pytest.approx(1.0, abs=1e-12)


def test_unit_boxes_offset_half_along_x_iou_one_third():
    assert box_iou(unit_box(), unit_box(x=0.5)) == pytest.approx(1.0 / 3.0, abs=1e-9)


def test_boxes_rotated_45_degrees():
    # A unit square and the same square turned 45 deg: the overlap is a regular
    # octagon of side sqrt(2) - 1, area 2 (1 + sqrt 2) s^2 = 2 (sqrt 2 - 1).
    octagon = 2.0 * (math.sqrt(2.0) - 1.0)
    expected = octagon / (2.0 - octagon)
    assert box_iou(unit_box(), unit_box(yaw=math.pi / 4)) == pytest.approx(expected, abs=1e-9)


def test_rotated_boxes_with_vertical_offset():
    # Same footprints, half the height in common: volumes 1, intersection octagon * 0.5.
    octagon = 2.0 * (math.sqrt(2.0) - 1.0)
    inter = octagon * 0.5
    assert box_iou(unit_box(), unit_box(z=0.5, yaw=math.pi / 4)) == pytest.approx(inter / (2.0 - inter), abs=1e-9)


def test_yaw_by_90_degrees_is_the_same_square():
    assert box_iou(unit_box(), unit_box(yaw=math.pi / 2)) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("other", [unit_box(x=1.5), unit_box(z=1.01), unit_box(x=3.0, yaw=0.3)])
def test_disjoint_boxes_iou_0(other):
    assert box_iou(unit_box(), other) == 0.0


def test_translated_dense_plane_sampling():
    # Two identical grids of a plane (spacing h) shifted by d < h/2 along its normal:
    # every nearest neighbour is the point straight across, so CD = 2 d^2 exactly.
    h, d = 0.01, 0.003
    g = np.arange(0.0, 1.0 + 1e-9, h)
    X = np.stack(np.meshgrid(g, g, [0.0]), axis=-1).reshape(-1, 3)
    Y = X + [0.0, 0.0, d]
    assert chamfer_distance(X, Y) == pytest.approx(2 * d * d, abs=1e-12)
    assert f_score(X, Y, tau=0.1) == (1.0, 1.0, 1.0)
    assert f_score(X, Y, tau=0.001) == (0.0, 0.0, 0.0)


def test_translated_random_plane_sampling():
    # Dense area-uniform samples of a square and the same samples 5 cm above it: any
    # other point is farther than the one straight across, so CD = 2 * 0.05^2.
    plane = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    X = sample_surface(plane, 40000, seed=1).points
    Y = X + [0.0, 0.0, 0.05]
    assert chamfer_distance(X, Y) == pytest.approx(2 * 0.05**2, abs=1e-6)


def test_f_score_precision_recall_asymmetric():
    # X has 3 points near Y's single point and 1 far away.
    Y = np.zeros((1, 3))
    X = np.array([[0.01, 0, 0], [0, 0.02, 0], [0, 0, 0.03], [5.0, 0, 0]])
    f, p, r = f_score(X, Y)
    assert (p, r) == (0.75, 1.0)
    assert f == pytest.approx(2 * 0.75 / 1.75)
    cd = chamfer_distance(X, Y)
    assert cd == pytest.approx((0.01**2 + 0.02**2 + 0.03**2 + 25.0) / 4 + 0.01**2)


def test_sample_surface_is_deterministic_uniform_and_on_surface():
    # A 1 x 1 square next to a 3 x 1 rectangle: 1/4 of the points must land on the square.
    mesh = trimesh.Trimesh(
        [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [4, 0, 0], [4, 1, 0]],
        [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]],
        process=False,
    )
    a, b = sample_surface(mesh, 10000, seed=7).points, sample_surface(mesh, 10000, seed=7).points
    assert a.shape == (10000, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, sample_surface(mesh, 10000, seed=8).points)
    assert np.all(a[:, 2] == 0)
    assert a[:, :2].min() >= 0 and a[:, 0].max() <= 4 and a[:, 1].max() <= 1
    assert np.mean(a[:, 0] < 1.0) == pytest.approx(0.25, abs=0.015)


def test_sample_surface_rejects_degenerate_mesh():
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False)
    with pytest.raises(Pano3DError, match="area"):
        sample_surface(flat, N_POINTS)


def test_oriented_box_from_points_recovers_a_turned_box():
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-0.25, 0.25) for z in (0, 0.8)])
    yaw = 0.6
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    pts = corners @ R.T + [2.0, -1.0, 0.5]
    box = oriented_box_from_points(pts, yaw)
    np.testing.assert_allclose(box.centre, [2.0, -1.0, 0.9], atol=1e-12)
    np.testing.assert_allclose(box.extents, [2.0, 0.5, 0.8], atol=1e-12)


def test_oriented_box_of_mesh_with_transform():
    mesh = trimesh.creation.box(extents=(1.0, 0.5, 0.25))
    yaw, S, t = 1.1, np.array([2.0, 3.0, 4.0]), np.array([0.5, 1.5, -1.0])
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag(S)
    T[:3, 3] = t
    assert yaw_of_transform(T) == pytest.approx(yaw)
    box = oriented_box_of_mesh(mesh, T)
    np.testing.assert_allclose(box.extents, [2.0, 1.5, 1.0], atol=1e-12)
    np.testing.assert_allclose(box.centre, t, atol=1e-12)


def test_scene_metrics_aggregates_and_counts_failures_as_iou_0():
    rng = np.random.default_rng(0)
    P = [rng.random((500, 3)), rng.random((500, 3)) + [5, 0, 0]]
    boxes = [unit_box(0.5, 0.5, 0.5), unit_box(5.5, 0.5, 0.5)]
    perfect = scene_metrics(P, P, boxes, boxes)
    assert (perfect.cd_o, perfect.f_score_o, perfect.iou_b) == (0.0, 1.0, 1.0)
    assert (perfect.cd_s, perfect.f_score_s) == (0.0, 1.0)
    half = scene_metrics([P[0], None], P, [boxes[0], None], boxes)
    assert half.iou_b == 0.5 and half.f_score_o == 0.5 and half.cd_o == 0.0 and half.n_failed == 1
    assert not half.objects[1].placed and math.isnan(half.objects[1].chamfer)
    assert half.cd_s > 0.0 and half.f_score_s < 1.0  # the missing object's points are unmatched
    means = mean_over_scenes([perfect, half])
    assert means["iou_b"] == 0.75 and means["n_failed"] == 1.0


def test_object_metrics_needs_one_prediction_per_object():
    with pytest.raises(Pano3DError, match="one prediction"):
        object_metrics([None], [np.zeros((3, 3)), np.zeros((3, 3))], [None], [unit_box(), unit_box()])
