"""HorizonNet's post-processing (`models.layout.postprocess`) on hand-made network
outputs: the exact floor and ceiling boundaries and corner peaks of known rooms, written
in HorizonNet's own terms (angles below the horizon, columns from the panorama's left
edge), must give back the room in our world frame (docs/conventions.md) and its ceiling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from models.layout.postprocess import ceiling_ratio, columns, corner_columns, floor_polygon
from pipeline.errors import Pano3DError

H_CAM, CEILING = 1.6, 2.7
ROWS, W = 512, 1024


def _ray_distance(poly: np.ndarray, d: np.ndarray) -> float:
    """Distance from the origin along unit direction d to the polygon's nearest edge."""
    best = math.inf
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        e = b - a
        M = np.array([[d[0], -e[0]], [d[1], -e[1]]])
        if abs(np.linalg.det(M)) < 1e-12:
            continue
        t, s = np.linalg.solve(M, a)
        if t > 1e-9 and -1e-9 <= s <= 1 + 1e-9:
            best = min(best, t)
    return best


def network_output(room: np.ndarray, sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """HorizonNet's bon (2, W) and cor (1, W) for a camera at the origin, H_CAM above the
    floor of `room` ((N, 2) world x-y metres, every wall visible), ceiling CEILING high:
    the exact boundaries and a Gaussian bump of logits at every corner's column."""
    col = np.arange(W)
    lon = 2 * math.pi * ((col + 0.5) / W - 0.5)  # our longitude (section 2)
    r = np.array([_ray_distance(room, np.array([math.sin(t), math.cos(t)])) for t in lon])
    floor_below = np.arctan2(H_CAM, r)  # HorizonNet: positive below the horizon
    ceiling_below = -np.arctan2(CEILING - H_CAM, r)
    corner_cols = (np.arctan2(room[:, 0], room[:, 1]) / (2 * math.pi) + 0.5) * W - 0.5
    gap = np.abs(col[:, None] - corner_cols[None, :])
    gap = np.minimum(gap, W - gap).min(axis=1)
    prob = np.clip(np.exp(-0.5 * (gap / sigma) ** 2), 1e-4, 1 - 1e-4)
    return np.stack([ceiling_below, floor_below]), np.log(prob / (1 - prob))[None]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    pa, pb = Polygon(a), Polygon(b)
    return pa.intersection(pb).area / pa.union(pb).area


def _turn(poly: np.ndarray, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return poly @ np.array([[c, s], [-s, c]])


# Off-centre: the wall at +X is 4 m away, at -X 1 m; a mirrored longitude would swap them.
RECTANGLE = np.array([[-1.0, -2.0], [4.0, -2.0], [4.0, 3.0], [-1.0, 3.0]])
# An L (6 corners), the camera where both arms meet so that every wall is seen.
L_ROOM = np.array([[-1.0, -1.0], [5.0, -1.0], [5.0, 1.5], [1.5, 1.5], [1.5, 4.0], [-1.0, 4.0]])
# Not Manhattan: a pentagon with corners of 90, 135 and 108-odd degrees.
PENTAGON = np.array([[-2.0, -1.5], [2.5, -1.5], [3.5, 1.0], [1.0, 3.0], [-2.0, 2.0]])


@pytest.mark.parametrize("yaw", [0.0, 25.0])
def test_a_rectangular_room_comes_back_in_our_frame(yaw):
    room = _turn(RECTANGLE, yaw)
    bon, cor = network_output(room)
    c = columns(bon, cor, ROWS)
    assert (c.floor_lat < 0).all() and (c.ceiling_lat > 0).all()
    poly = floor_polygon(c, manhattan=True) * H_CAM
    assert len(poly) == 4
    assert Polygon(poly).exterior.is_ccw
    assert _iou(poly, room) > 0.97
    back = _turn(poly, -yaw)
    # Longitude origin and direction: the far wall is at +X (4 m), the near one at -X.
    assert back[:, 0].max() == pytest.approx(4.0, abs=0.1)
    assert back[:, 0].min() == pytest.approx(-1.0, abs=0.05)
    assert back[:, 1].max() == pytest.approx(3.0, abs=0.1)
    assert (1 + ceiling_ratio(c)) * H_CAM == pytest.approx(CEILING, rel=0.01)


def test_an_l_shaped_room_keeps_its_six_corners():
    bon, cor = network_output(L_ROOM)
    poly = floor_polygon(columns(bon, cor, ROWS), manhattan=True) * H_CAM
    assert len(poly) == 6
    assert _iou(poly, L_ROOM) > 0.95


def test_a_general_room_needs_the_general_fit():
    bon, cor = network_output(PENTAGON)
    c = columns(bon, cor, ROWS)
    general = floor_polygon(c, manhattan=False) * H_CAM
    assert len(general) == 5 and _iou(general, PENTAGON) > 0.95
    # Forced to right angles, the 135-degree corner cannot be followed as well.
    assert _iou(floor_polygon(c, manhattan=True) * H_CAM, PENTAGON) < _iou(general, PENTAGON)


def test_corners_are_peaks_apart_and_a_manhattan_room_gets_at_least_four():
    prob = np.full(W, 0.01)
    prob[[100, 110, 400]] = [0.9, 0.8, 0.7]  # 110 lies within the radius of the stronger 100
    found = corner_columns(prob, manhattan=False)
    assert 100 in found and 400 in found and 110 not in found
    # Two strong peaks are too few for a room: the four strongest candidates are taken.
    assert len(found) == 4 and len(corner_columns(prob, manhattan=True)) == 4


def test_a_peak_across_the_seam_suppresses_its_neighbour_on_the_other_side():
    prob = np.full(W, 0.01)
    prob[[2, W - 3, W - 20, 300, 600]] = [0.9, 0.85, 0.8, 0.8, 0.8]
    found = corner_columns(prob, manhattan=True)
    assert 2 in found and W - 3 not in found and W - 20 in found  # 5 and 22 columns apart


def test_too_few_corners_is_a_clear_error():
    c = columns(np.stack([np.full(4, -0.5), np.full(4, 0.5)]), np.zeros(4), ROWS)
    with pytest.raises(Pano3DError, match="corner"):
        floor_polygon(c)
