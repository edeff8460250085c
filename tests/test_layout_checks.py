"""A layout that cannot be absurd (issue 18): every check of `check_layout`, every
fallback of `room_layout`, and one camera height for objects and room in the stages."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from shapely.geometry import Point, Polygon
from test_background import polygon_iou, render_room

from pipeline.background import room_layout
from pipeline.background.doorway import doorway_room
from pipeline.background.layout import consensus_polygon, trace_boundaries
from pipeline.background.robust import check_layout
from pipeline.config import PipelineConfig
from pipeline.scene import Asset, Layout, ObjectResult, Panorama, SceneInputs
from pipeline.stages.background import classical
from pipeline.stages.base import PipelineState, StageContext

SQUARE = np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])
RECT = np.array([[-2.0, -1.5], [3.0, -1.5], [3.0, 2.5], [-2.0, 2.5]])


@pytest.fixture(scope="module")
def room_rgb():
    return render_room(RECT)


def test_each_check_rejects_its_absurd_layout():
    assert check_layout(Layout(1.5, 2.7, SQUARE)) is None
    assert "camera" in check_layout(Layout(1.5, 2.7, SQUARE + 5.0))
    assert "cross" in check_layout(Layout(1.5, 2.7, SQUARE[[0, 2, 1, 3]]))
    assert "small" in check_layout(Layout(1.5, 2.7, SQUARE * 0.1))
    assert "far" in check_layout(Layout(1.5, 2.7, SQUARE * 12.0))  # a 48 m room for a 1.5 m camera
    assert "ceiling" in check_layout(Layout(1.5, 1.55, SQUARE))
    assert "ceiling" in check_layout(Layout(1.5, 9.0, SQUARE))
    inside, outside = np.array([[1.0, 1.0], [2.2, 0.0]]), np.array([[1.0, 1.0], [3.0, 0.0]])
    assert check_layout(Layout(1.5, 2.7, SQUARE), inside) is None  # within the margin of a wall
    assert "1 of the objects' 2 floor contacts" in check_layout(Layout(1.5, 2.7, SQUARE), outside)


def test_two_traces_that_fit_alike_but_disagree_keep_the_floor_both_found():
    # The second trace ran out through an opening: a 6 m lobe beyond the far wall.
    lobe = np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 8.0], [-2.0, 8.0]])
    kept = consensus_polygon([lobe, SQUARE], [1.0, 1.1])
    assert Polygon(kept).area == pytest.approx(16.0)
    assert Polygon(kept).symmetric_difference(Polygon(SQUARE)).area < 1e-9
    assert Polygon(kept).exterior.is_ccw
    # A rival that explains the image clearly worse, or one that agrees, changes nothing.
    assert np.array_equal(consensus_polygon([lobe, SQUARE], [1.0, 1.5]), lobe)
    near = SQUARE * np.array([1.0, 1.2])
    assert np.array_equal(consensus_polygon([near, SQUARE], [1.0, 1.0]), near)
    # No shared floor around the camera: the best fit stands.
    beside = SQUARE + np.array([3.0, 0.0])
    assert np.array_equal(consensus_polygon([SQUARE, beside], [1.0, 1.0]), SQUARE)


def test_the_estimate_is_kept_when_it_passes(room_rgb):
    assert len(trace_boundaries(room_rgb, []).near_edges) == 0  # no doorway around the camera
    found = room_layout(room_rgb, [], 1.5)
    assert found.layout.source == "estimate" and found.warnings == []
    assert Polygon(found.layout.polygon).intersection(Polygon(RECT)).area / Polygon(RECT).area > 0.9


def test_objects_outside_the_estimate_give_a_rectangle_that_holds_them(room_rgb):
    contacts = np.array([[0.5, 4.0], [0.8, 4.2]])  # 1.5 m beyond the far wall
    found = room_layout(room_rgb, [], 1.5, contacts=contacts)
    lay = found.layout
    assert lay.source == "rectangle" and lay.camera_height == 1.5
    assert "floor contacts lie outside" in found.warnings[0] and "rectangle" in found.warnings[0]
    shape = Polygon(lay.polygon)
    assert all(shape.contains(Point(*p)) for p in contacts) and len(lay.polygon) == 4
    # The other walls still come from the floor boundary.
    assert np.min(lay.polygon[:, 0]) == pytest.approx(-2.0, abs=0.15)
    assert np.max(lay.polygon[:, 0]) == pytest.approx(3.0, abs=0.2)
    assert check_layout(lay, contacts) is None


def test_no_boundaries_give_a_box_at_the_given_camera_height():
    blank = np.full((64, 128, 3), 128, np.uint8)
    found = room_layout(blank, [], 1.48, footprints=[np.array([[2.0, 2.0], [2.5, 3.0]])])
    assert found.layout.source == "box" and found.layout.camera_height == 1.48
    assert "using a box" in found.warnings[-1]
    assert Polygon(found.layout.polygon).contains(Point(2.5, 3.0))
    # Image alone and nothing measured: the default camera height, never an exception.
    assert room_layout(blank, []).layout.camera_height == 1.6
    with pytest.raises(Exception, match="must be"):
        room_layout(np.zeros((10, 10, 3), np.uint8), [])


# A bedroom with a closet in its far wall; the camera stands in the closet's 1 m opening,
# 3 cm inside it, as photographers take closets they cannot stand in.
CLOSET = np.array([[-0.5, -0.03], [0.5, -0.03], [0.5, 0.77], [-0.5, 0.77]])
BEDROOM_AND_CLOSET = np.array(
    [[-1.8, -3.5], [2.2, -3.5], [2.2, -0.03], [0.5, -0.03], [0.5, 0.77], [-0.5, 0.77], [-0.5, -0.03], [-1.8, -0.03]]
)


@pytest.fixture(scope="module")
def closet_rgb():
    return render_room(BEDROOM_AND_CLOSET)


def test_a_camera_in_a_closet_doorway_gets_the_closet_unless_objects_stand_outside_it(closet_rgb):
    rgb = closet_rgb
    # Only the jambs, 0.5 m away on either side, and the closet's back corners are near.
    edges = np.degrees(trace_boundaries(rgb, []).near_edges)
    assert np.sort(np.abs(edges))[-2:] == pytest.approx([90.0, 90.0], abs=6.0)
    found = room_layout(rgb, [], 1.5)
    assert polygon_iou(found.layout.polygon, CLOSET) > 0.9 and found.layout.source == "estimate"
    assert "stands in an opening" in found.warnings[0] and "0.8 m^2 of the 14." in found.warnings[0]
    # A bed in the bedroom: the room must hold it, so the union stays; so it does when asked.
    bed = np.array([[0.0, -2.0], [1.0, -2.5]])
    for kept in (room_layout(rgb, [], 1.5, contacts=bed), room_layout(rgb, [], 1.5, doorway=False)):
        assert polygon_iou(kept.layout.polygon, BEDROOM_AND_CLOSET) > 0.9 and kept.warnings == []


@pytest.mark.parametrize("doorway", [True, False])
def test_the_background_stage_takes_the_doorway_setting(closet_rgb, doorway):
    config = PipelineConfig(
        camera_height=1.5,
        background={"backend": "classical", "gaussian_height": 64, "room_mesh": False, "doorway": doorway},
    )
    ctx = StageContext("background", config, Path("."), None, lambda *a: None, lambda: None)
    state = PipelineState(inputs=SceneInputs(Panorama(closet_rgb), []), camera_height=1.5)
    polygon = classical(state, ctx)["background"].layout.polygon
    assert polygon_iou(polygon, CLOSET if doorway else BEDROOM_AND_CLOSET) > 0.9


def test_the_doorway_cut_needs_two_edges_apart_and_a_small_room_on_one_side():
    def cut(edges_deg, polygon=BEDROOM_AND_CLOSET):
        return doorway_room(polygon, np.radians(edges_deg), 1.5)

    assert polygon_iou(cut([-90.0, 90.0]), CLOSET) > 0.9
    assert cut([90.0]) is None and cut([60.0, 90.0]) is None  # one edge, or both on one side
    # The side in front is a 4 m^2 alcove of a hall, not a closet: nothing is cut.
    alcove = np.array(
        [[-2.0, -1.0], [2.0, -1.0], [2.0, 0.0], [4.0, 0.0], [4.0, 8.0], [-4.0, 8.0], [-4.0, 0.0], [-2.0, 0.0]]
    )
    assert cut([-90.0, 90.0], alcove) is None and cut([-90.0, 90.0], alcove * 0.85) is not None
    # A small room cut in about two halves by edges inside it stays whole.
    assert cut([-90.0, 90.0], np.array([[-0.8, -0.6], [0.8, -0.6], [0.8, 0.8], [-0.8, 0.8]])) is None
    # Between two facing door frames in a corridor 1 m wide: the side 0.8 m deep is no room.
    corridor = np.array([[-0.5, -0.8], [0.5, -0.8], [0.5, 3.2], [-0.5, 3.2]])
    assert cut([-90.0, 90.0], corridor) is None


def _placed_state(rgb: np.ndarray, camera_height: float) -> PipelineState:
    """A state whose one object (a 0.6 m cube standing 2 m ahead) was placed for a camera
    `camera_height` above the floor, as the depth stage's estimate left it."""
    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    obj = ObjectResult("box_0", "box", asset=Asset("test", cube))
    T = np.diag([0.6, 0.6, 0.6, 1.0])
    T[:3, 3] = [0.0, 2.0, -camera_height + 0.3]
    obj.place("align", T)
    return PipelineState(inputs=SceneInputs(Panorama(rgb), []), camera_height=camera_height, objects={"box_0": obj})


@pytest.mark.parametrize("layout", ["box", "estimate"])
def test_the_room_keeps_the_camera_height_the_objects_stand_at(room_rgb, layout):
    config = PipelineConfig(
        background={"backend": "classical", "gaussian_height": 64, "room_mesh": False, "layout": layout}
    )
    ctx = StageContext("background", config, Path("."), None, lambda *a: None, lambda: None)
    delta = classical(_placed_state(room_rgb, 1.48), ctx)
    assert delta["background"].layout.camera_height == pytest.approx(1.48)
    assert "camera_height" not in delta  # the objects' height stands


def test_the_depth_stage_falls_back_when_the_room_cuts_through_an_object(room_rgb, tmp_path):
    """An object of no known label whose floor contact lies 8 m ahead, beyond the wall 2.5 m ahead: the
    floor prior's room becomes a rectangle holding it, at the same camera height."""
    from pipeline.scene import Instance
    from pipeline.stages.depth import floor_prior

    H = room_rgb.shape[0]
    mask = np.zeros(room_rgb.shape[:2], bool)
    row = int(round(H * (0.5 + math.radians(10.0) / math.pi)))  # latitude -10 deg: 8.5 m at h 1.5
    mask[row - 12 : row, H - 6 : H + 6] = True  # around longitude 0 (+y)
    inputs = SceneInputs(Panorama(room_rgb), [Instance("thing_0", "thing", mask=mask)], camera_height=1.5)
    state = PipelineState(inputs=inputs, camera_height=1.5, objects={"thing_0": ObjectResult("thing_0", "thing")})
    ctx = StageContext("depth", PipelineConfig(), tmp_path, None, lambda *a: None, lambda: None)
    out = floor_prior(state, ctx)
    contact = out["constraints"]["thing_0"]
    assert contact.kind == "floor" and contact.contacts[:, 1].max() > 6.0
    layout = out["background"].layout
    assert layout.source == "rectangle" and layout.camera_height == out["camera_height"] == 1.5
    assert check_layout(layout, contact.contacts[:, :2]) is None
    assert any("floor contacts lie outside" in w for w in out["inputs"].warnings)


def test_a_box_room_asked_for_is_not_replaced_by_the_floor_priors_estimate(room_rgb, tmp_path):
    """background.layout=box without depth: the floor prior keeps the estimated room's camera
    height (the image's measurement) but hands no room on, so the background stage builds the
    box the user asked for, at that height."""
    import json

    from pipeline.scene import Instance
    from pipeline.stages.depth import floor_prior

    H = room_rgb.shape[0]
    mask = np.zeros(room_rgb.shape[:2], bool)
    row = int(round(H * (0.5 + math.radians(35.0) / math.pi)))
    mask[row - 8 : row, H - 6 : H + 6] = True
    heights = {}
    for layout in ("estimate", "box"):
        inputs = SceneInputs(Panorama(room_rgb), [Instance("thing_0", "thing", mask=mask)])
        state = PipelineState(inputs=inputs, camera_height=1.6, objects={"thing_0": ObjectResult("thing_0", "thing")})
        config = PipelineConfig(background={"layout": layout})
        out = floor_prior(state, StageContext("depth", config, tmp_path / layout, None, lambda *a: None, lambda: None))
        heights[layout] = out["camera_height"]
        summary = json.loads((tmp_path / layout / "depth" / "floor_prior.json").read_text())
        if layout == "box":
            assert "background" not in out
            assert summary["layout"] == "none: background.layout=box builds the room"
        else:
            assert out["background"].layout.source != "box"
    assert heights["box"] == heights["estimate"] != 1.6


def test_the_ratio_prior_settles_what_the_image_leaves_open():
    """No evidence at all (a flat cost): the ceiling/camera ratio is the prior's median,
    not an end of the searched range."""
    from pipeline.background.boundaries import RATIO_PRIOR, _best_ratio

    floor_lat = -np.radians(np.linspace(2.0, 80.0, 60))
    ceiling_lat = np.radians(np.linspace(2.0, 80.0, 60))
    flat = np.zeros((60, 64))
    ratio = _best_ratio(flat, flat, floor_lat, ceiling_lat, 0.1, 1.5)
    assert ratio == pytest.approx(RATIO_PRIOR[0], rel=0.03)


def test_a_gap_in_a_wall_is_closed_but_a_farther_room_part_is_kept():
    """Columns seen through a door in the wall 2 m ahead (a wall 5 m ahead behind it)
    belong to the near wall; a farther wall that the path does not leave the near wall
    for and come back from (an L-shaped room's other arm) stays."""
    from pipeline.background.walls import Line, close_openings

    W = 360
    lon = np.radians(np.arange(W) + 0.5 - 180.0)
    d = np.stack([np.sin(lon), np.cos(lon)], axis=1)
    ahead, behind = Line(math.pi / 2, 2.0), Line(math.pi / 2, 5.0)  # y = 2 and y = 5
    right, back, left = Line(0.0, 2.0), Line(-math.pi / 2, 2.0), Line(math.pi, 2.0)
    lines = [ahead, behind, right, back, left]
    labels = np.full(W, 3)  # back wall by default
    deg = np.degrees(lon)
    labels[(deg > -45) & (deg < 45)] = 0
    labels[(deg >= 45) & (deg < 135)] = 2
    labels[(deg <= -45) & (deg > -135)] = 4
    base = labels.copy()
    door = (deg > -10) & (deg < 12)
    labels[door] = 1
    closed = close_openings(labels, lines, d)
    assert (closed[door] == 0).all() and (closed[~door] == labels[~door]).all()
    # The far wall seen at the end of the near one, never returning to it: kept.
    arm = base.copy()
    arm[(deg > 20) & (deg < 45)] = 1
    assert (close_openings(arm, lines, d) == arm).all()


def _door_at_a_corner(lon: np.ndarray, door_from: float = 1.2):
    """A 4 x 3.5 room (x in [-2, 2], y in [-1.5, 2], camera at the origin, units of h)
    with a door at the right end of the wall ahead (x in [door_from, 2] of y = 2) into
    a room beyond, whose far wall is y = 5: per column of longitude lon (W,) the
    distance to the room's walls, the distance the floor boundary runs to, and whether
    the column looks through the door."""
    d = np.stack([np.sin(lon), np.cos(lon)], axis=1)
    with np.errstate(divide="ignore"):
        t = np.stack(
            [
                np.where(d[:, 1] > 0, 2.0 / d[:, 1], np.inf),
                np.where(d[:, 0] > 0, 2.0 / d[:, 0], np.inf),
                np.where(d[:, 1] < 0, -1.5 / d[:, 1], np.inf),
                np.where(d[:, 0] < 0, -2.0 / d[:, 0], np.inf),
            ]
        )
    room = t.min(axis=0)
    door = (np.abs(room * d[:, 1] - 2.0) < 1e-9) & (room * d[:, 0] > door_from)
    floor = np.where(door, 5.0 / np.maximum(d[:, 1], 1e-9), room)
    return room, floor, door


#: The 4 x 3.5 room of `_door_at_a_corner`, as a polygon.
_ROOM = Polygon([(-2.0, -1.5), (2.0, -1.5), (2.0, 2.0), (-2.0, 2.0)])


def _joint_trace(floor: np.ndarray, ratio: float) -> list:
    """The two observations of a joint trace whose floor boundary runs to the distances
    floor (W,) and whose ceiling, tied to it by the ratio, repeats it."""
    from pipeline.background.walls import Observation

    ones = np.ones(len(floor))
    return [Observation(-1.0, np.arctan2(-1.0, floor), ones), Observation(ratio, np.arctan2(ratio, floor), ones)]


def _room_iou(poly: np.ndarray) -> float:
    p = Polygon(poly)
    return p.intersection(_ROOM).area / p.union(_ROOM).area


def test_the_ceiling_is_also_traced_on_its_own():
    """A painted room whose floor runs through a door into the next room while the
    ceiling line runs on above it: the joint trace (ceiling tied to the floor by the
    ratio) leaves the ceiling line there in the colour pass, the ceiling traced on
    its own keeps to it in both passes."""
    from pipeline.background.boundaries import detect_boundaries
    from pipeline.geometry.equirect import pixel_grid_lonlat

    h, ratio = 128, 0.7
    lon, lat = pixel_grid_lonlat(h)
    room, floor, door = _door_at_a_corner(lon, door_from=0.6)
    floor_lat, ceiling_lat = np.arctan2(-1.0, floor), np.arctan2(ratio, room)
    rgb = np.empty((h, 2 * h, 3))
    rgb[:] = (200, 190, 170)  # wall
    rgb[lat[:, None] < floor_lat[None, :]] = (110, 80, 60)
    rgb[lat[:, None] > ceiling_lat[None, :]] = (235, 235, 235)
    rgb = np.clip(rgb + np.random.default_rng(0).normal(0.0, 2.0, rgb.shape), 0, 255).astype(np.uint8)
    pixel = math.pi / h
    edges, colour = detect_boundaries(rgb, np.zeros((h, 2 * h), bool))
    assert np.median(np.abs(colour.ceiling_lat[door] - ceiling_lat[door])) > 3 * pixel
    for b in (edges, colour):
        assert np.abs(b.free_ceiling_lat - ceiling_lat).max() < 1.5 * pixel
        assert (b.free_ceiling_weight[door] > 0.9).all()


def test_a_door_at_a_walls_end_is_closed_where_the_ceiling_runs_on_above_it():
    """The floor boundary runs through the door into the next room; the joint trace's
    ceiling follows it. The ceiling traced on its own stops at the wall above the door
    (at a height the ratio need not match): the wall runs across. Where the ceiling
    line also runs into the farther part (an L-shaped room's other arm), it stays."""
    from pipeline.background.walls import Observation, fit_floor_polygon

    lon = np.radians(np.arange(360) + 0.5 - 180.0)
    room, floor, door = _door_at_a_corner(lon)
    ratio, ones = 0.7, np.ones(len(lon))
    observations = _joint_trace(floor, ratio)
    pixel = 2 * math.pi / len(lon)

    seen_through = fit_floor_polygon(lon, observations, pixel)
    assert _room_iou(seen_through.polygon) < 0.9  # the next room's floor is taken in
    # The ceiling line at 0.5 h (not the 0.7 the ratio says): above the door on the wall.
    header = Observation(ratio, np.arctan2(0.5, room), ones)
    bridged = fit_floor_polygon(lon, observations, pixel, header=header)
    assert _room_iou(bridged.polygon) > 0.98
    assert bridged.misfit == pytest.approx(seen_through.misfit)
    # The ceiling line running into the farther part too: no header, nothing closed.
    arm = Observation(ratio, np.arctan2(0.5, floor), ones)
    assert _room_iou(fit_floor_polygon(lon, observations, pixel, header=arm).polygon) == pytest.approx(
        _room_iou(seen_through.polygon)
    )


def test_furniture_against_a_wall_gives_way_to_the_ceiling_that_runs_on_above_it():
    """A cabinet 0.6 h deep along the left wall (x = -2) hides its floor-wall line: the
    floor boundary runs along the cabinet's foot, and the joint trace's ceiling with
    it, but the ceiling traced on its own keeps to the wall, at the room's height, so
    the wall is kept. The same line read on the cabinet's front would stand at 0.7 x
    the room's height: parallel walls are told apart by the ratio."""
    from pipeline.background.walls import Observation, fit_floor_polygon

    lon = np.radians(np.arange(360) + 0.5 - 180.0)
    room, _, _ = _door_at_a_corner(lon, door_from=2.0)  # no door
    d = np.stack([np.sin(lon), np.cos(lon)], axis=1)
    y_at_wall = np.where(d[:, 0] < 0, -2.0 / np.minimum(d[:, 0], -1e-9), np.inf) * d[:, 1]
    cabinet = (np.abs(room * d[:, 0] + 2.0) < 1e-9) & (y_at_wall > -0.6) & (y_at_wall < 1.2)
    floor = np.where(cabinet, -1.4 / np.minimum(d[:, 0], -1e-9), room)
    ratio, ones = 0.7, np.ones(len(lon))
    observations = _joint_trace(floor, ratio)
    pixel = 2 * math.pi / len(lon)

    hidden = fit_floor_polygon(lon, observations, pixel)
    assert _room_iou(hidden.polygon) < 0.95  # the cabinet's front taken for the wall
    kept = fit_floor_polygon(lon, observations, pixel, header=Observation(ratio, np.arctan2(ratio, room), ones))
    assert _room_iou(kept.polygon) > 0.98


def test_the_rectangle_takes_the_wall_the_ceiling_shows_across_a_wide_opening():
    """Through an opening over most of the right wall (x = 2) the floor boundary runs
    on to the next room's wall (x = 5), and the joint trace's ceiling with it; the
    ceiling traced on its own stops at the wall above the opening. The rectangle
    fallback pools both readings (`layout.wall_evidence`), so the ceiling's carries
    the wall; the floor and the joint ceiling alone put it in the next room."""
    from pipeline.background.boundaries import Boundaries
    from pipeline.background.layout import _observations, wall_evidence
    from pipeline.background.robust import rectangle_layout

    W, ratio = 512, 0.7
    lon = np.radians((np.arange(W) + 0.5) * 360.0 / W - 180.0)
    room, _, _ = _door_at_a_corner(lon, door_from=2.0)  # the plain 4 x 3.5 room
    d = np.stack([np.sin(lon), np.cos(lon)], axis=1)
    on_right = np.abs(room * d[:, 0] - 2.0) < 1e-9
    y = room * d[:, 1]
    opening = on_right & (y > -1.2) & (y < 1.8)
    floor = np.where(opening, 5.0 / np.maximum(d[:, 0], 1e-9), room)
    ones = np.ones(W)
    b = Boundaries(
        np.arctan2(-1.0, floor),
        ones,
        np.arctan2(ratio, floor),
        ones,
        ratio,
        np.arctan2(ratio, room),
        ones,
    )

    def iou(evidence):
        return _room_iou(rectangle_layout(lon, evidence, 1.0, ratio, 2 * math.pi / W).polygon)

    assert iou(_observations(b)) < 0.8
    assert iou(wall_evidence(b)) > 0.97
