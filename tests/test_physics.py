"""Contact physics (issue 7): floor contact, order-independent minimal separation,
bounded moves, room containment, and the stage's records."""

import math

import numpy as np
import pytest
import trimesh

from pipeline.config import PipelineConfig
from pipeline.geometry.boxes import OrientedBox, box_iou, oriented_box_of_mesh
from pipeline.geometry.transforms import affine_from_rts, yaw_matrix
from pipeline.physics.contact import EPS, push, settle, shifted
from pipeline.runner import PipelineState, StageContext
from pipeline.scene import Asset, Background, Layout, ObjectResult, Panorama, SceneInputs
from pipeline.stages.physics import contact

FLOOR = -1.5


def box(x, y, z0, ex, ey, ez, yaw=0.0) -> OrientedBox:
    return OrientedBox((x, y, z0 + ez / 2), (ex, ey, ez), yaw)


def _overlap(a: OrientedBox, b: OrientedBox) -> bool:
    return box_iou(a, b) > 1e-9 and push(a, b) is not None


def test_two_overlapping_boxes_end_separated_with_minimal_moves_in_any_order():
    a = box(0.0, 2.0, FLOOR, 1.0, 1.0, 1.0)
    b = box(0.8, 2.1, FLOOR, 1.0, 1.0, 1.0)  # 0.2 m into a along x
    first = settle([a, b], FLOOR)
    second = settle([b, a], FLOOR)
    assert np.allclose(first.moves, second.moves[::-1], atol=1e-9)
    moved = [shifted(x, m) for x, m in zip([a, b], first.moves)]
    assert not _overlap(*moved) and not first.overlaps
    # minimal: the 0.2 m overlap is undone along x only, half each
    assert np.allclose(first.moves, [[-0.1, 0, 0], [0.1, 0, 0]], atol=EPS)
    assert np.abs(first.moves).sum() == pytest.approx(0.2, abs=EPS)


def test_many_boxes_are_separated_the_same_whatever_their_order():
    rng = np.random.default_rng(0)
    boxes = [
        box(*rng.uniform(-1, 1, 2), FLOOR, *rng.uniform(0.4, 0.9, 3), yaw=rng.uniform(0, math.pi)) for _ in range(6)
    ]
    ref = settle(boxes, FLOOR, max_move=1.0)
    perm = rng.permutation(len(boxes))
    other = settle([boxes[i] for i in perm], FLOOR, max_move=1.0)
    assert np.allclose(ref.moves[perm], other.moves, atol=1e-9)


def test_a_floating_object_lands_on_the_floor_and_a_raised_one_stays():
    low = box(0.0, 2.0, FLOOR + 0.07, 0.5, 0.5, 0.5)  # 7 cm above: snapped
    sunk = box(2.0, 0.0, FLOOR - 0.05, 0.5, 0.5, 0.5)  # 5 cm into the floor: lifted
    high = box(-2.0, 0.0, FLOOR + 0.8, 0.5, 0.5, 0.5)  # on a wall, 80 cm up: left alone
    r = settle([low, sunk, high], FLOOR)
    assert r.moves[0] == pytest.approx([0, 0, -0.07]) and r.moves[1] == pytest.approx([0, 0, 0.05])
    assert np.allclose(r.moves[2], 0.0) and list(r.on_floor) == [True, True, False]


def test_moves_respect_the_bound():
    a = box(0.0, 2.0, FLOOR, 1.0, 1.0, 1.0)
    b = box(0.1, 2.0, FLOOR, 1.0, 1.0, 1.0)  # 0.9 m overlap: 0.45 m each wanted
    r = settle([a, b], FLOOR, max_move=0.3)
    assert np.all(np.linalg.norm(r.moves, axis=1) <= 0.3 + 1e-9)
    assert r.clamped.all() and r.overlaps == [(0, 1)]


def test_a_resting_object_is_lifted_out_of_its_support_never_pushed_down():
    table = box(0.0, 2.0, FLOOR, 1.0, 1.0, 0.75)
    lamp = box(0.0, 2.0, FLOOR + 0.72, 0.3, 0.3, 0.5)  # 3 cm into the table top
    r = settle([table, lamp], FLOOR)
    assert np.allclose(r.moves[0], 0.0)
    assert r.moves[1] == pytest.approx([0, 0, 0.03], abs=1e-6)


def test_objects_are_kept_inside_the_room():
    room = np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])
    through_wall = box(1.9, 0.0, FLOOR, 0.6, 0.6, 0.6)  # 0.2 m through the x = 2 wall
    r = settle([through_wall], FLOOR, room=room)
    assert r.moves[0] == pytest.approx([-0.2, 0, 0], abs=1e-6)


def _state(objects: list[tuple[str, np.ndarray]], layout: Layout | None = None) -> PipelineState:
    unit = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    inputs = SceneInputs(Panorama(np.zeros((8, 16, 3), np.uint8)), [])
    state = PipelineState(inputs=inputs, camera_height=-FLOOR, background=Background(layout=layout))
    for name, T in objects:
        obj = ObjectResult(name, "box", asset=Asset("test", unit))
        obj.place("align", T)
        state.objects[name] = obj
    return state


def test_the_stage_records_every_move(tmp_path):
    T_a = affine_from_rts(np.eye(3), [0.0, 2.0, FLOOR + 0.5 + 0.04], 1.0)  # floating 4 cm
    T_b = affine_from_rts(yaw_matrix(0.0), [0.9, 2.0, FLOOR + 0.5], 1.0)  # 10 cm into a
    T_c = affine_from_rts(np.eye(3), [-3.0, 0.0, FLOOR + 0.5], 1.0)  # untouched
    state = _state([("a", T_a), ("b", T_b), ("c", T_c)])
    ctx = StageContext("physics", PipelineConfig(), tmp_path, None, lambda *a, **k: None, lambda: None)
    contact(state, ctx)
    a, b, c = (state.objects[n] for n in "abc")
    assert [h.stage for h in a.history] == ["align", "physics"] and a.history[-1].score["floor"] == 1.0
    assert a.history[-1].score["dz"] == pytest.approx(-0.04)
    assert [h.stage for h in c.history] == ["align"]
    unit = a.asset.mesh
    assert not _overlap(oriented_box_of_mesh(unit, a.T), oriented_box_of_mesh(unit, b.T))
    move = np.array([b.history[-1].score[k] for k in ("dx", "dy", "dz")])
    assert np.allclose(b.T[:3, 3] - T_b[:3, 3], move)


def test_the_stage_uses_the_layout_when_there_is_one(tmp_path):
    room = np.array([[-1.0, 0.0], [1.0, 0.0], [1.0, 3.0], [-1.0, 3.0]])
    T = affine_from_rts(np.eye(3), [0.7, 2.0, FLOOR + 0.5], 1.0)  # 0.2 m through x = 1
    state = _state([("a", T)], Layout(camera_height=-FLOOR, polygon=room))
    contact(state, StageContext("physics", PipelineConfig(), tmp_path, None, lambda *a, **k: None, lambda: None))
    a = oriented_box_of_mesh(state.objects["a"].asset.mesh, state.objects["a"].T)
    # Against the wall x = 1 behind it, its front (x = 0.2, what the image shows) kept.
    assert a.centre[0] - a.extents[0] / 2 == pytest.approx(0.2, abs=1e-6)
    assert a.centre[0] + a.extents[0] / 2 == pytest.approx(1.0, abs=1e-6)


def test_an_object_far_outside_the_room_leaves_the_layout_in_doubt_not_the_object():
    room = np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])
    far_out = box(3.0, 0.0, FLOOR, 0.6, 0.6, 0.6)  # 1.3 m beyond the wall
    r = settle([far_out], FLOOR, max_move=0.3, room=room)
    assert np.allclose(r.moves[0], 0.0)


def test_floating_objects_are_set_on_what_is_under_them_or_the_floor():
    from pipeline.physics.support import decide_supports

    boxes = {
        "table_0": box(0.0, 2.0, FLOOR, 1.2, 0.8, 0.75),
        "table_lamp_0": box(0.1, 2.0, FLOOR + 1.2, 0.3, 0.3, 0.4),  # 0.45 m above the table top
        "chair_0": box(1.5, 1.0, FLOOR + 1.0, 0.5, 0.5, 0.9),  # 1 m up, nothing under it
        "tv_0": box(-2.0, 0.0, FLOOR + 0.6, 1.0, 0.1, 0.6),
    }  # on the floor by 0.6 m? no: set down
    labels = {"table_0": "table", "table_lamp_0": "table lamp", "chair_0": "chair", "tv_0": "television"}
    s = decide_supports(boxes, labels, FLOOR)
    assert s["table_0"].support == "floor" and np.allclose(s["table_0"].correction, np.eye(4))
    assert s["table_lamp_0"].support == "table_0" and s["table_lamp_0"].correction[2, 3] == pytest.approx(-0.45)
    assert s["chair_0"].support == "floor" and s["chair_0"].correction[2, 3] == pytest.approx(-1.0)
    assert s["tv_0"].support == "floor"


def test_a_wall_mounted_object_hangs_on_the_wall_behind_it_and_keeps_its_direction():
    from pipeline.physics.support import decide_supports

    mirror = box(0.0, 0.7, 0.0, 0.5, 0.05, 0.7)  # mid-room, 0.7 m from the camera
    cabinet = box(0.0, 1.8, FLOOR, 1.0, 0.5, 0.85)  # a sink cabinet, its back at y = 2.05
    labels = {"mirror_0": "mirror", "sink_cabinet_0": "sink cabinet"}
    s = decide_supports({"mirror_0": mirror, "sink_cabinet_0": cabinet}, labels, FLOOR)["mirror_0"]
    assert s.support == "wall"
    unit = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    T = affine_from_rts(np.eye(3), mirror.centre, mirror.extents)
    hung = oriented_box_of_mesh(unit, s.correction @ T)
    assert hung.centre[1] + hung.extents[1] / 2 == pytest.approx(2.05, abs=1e-6)  # flush with the wall
    direction = np.asarray(hung.centre) / np.linalg.norm(hung.centre)
    assert np.allclose(direction, np.asarray(mirror.centre) / np.linalg.norm(mirror.centre), atol=0.02)
    assert hung.extents[0] > 1.0  # seen from the same place, a mirror that far is that large
    room = np.array([[-2.0, -1.0], [2.0, -1.0], [2.0, 2.5], [-2.0, 2.5]])
    s = decide_supports({"mirror_0": mirror}, {"mirror_0": "mirror"}, FLOOR, room)["mirror_0"]
    hung = oriented_box_of_mesh(unit, s.correction @ T)
    assert s.support == "wall" and hung.centre[1] + hung.extents[1] / 2 == pytest.approx(2.5, abs=1e-6)


def test_the_stage_records_each_objects_support(tmp_path):
    state = _state([("a", affine_from_rts(np.eye(3), [0.0, 2.0, FLOOR + 1.5], 1.0))])  # 1 m up
    contact(state, StageContext("physics", PipelineConfig(), tmp_path, None, lambda *a, **k: None, lambda: None))
    a = state.objects["a"]
    assert a.support == "floor" and a.T[2, 3] == pytest.approx(FLOOR + 0.5)
    assert a.history[1].score["support"] == 1.0


def test_with_measured_depth_supports_only_move_objects_a_little():
    from pipeline.physics.support import decide_supports

    boxes = {
        "chair_0": box(1.5, 1.0, FLOOR + 1.0, 0.5, 0.5, 0.9),  # 1 m up: not moved
        "stool_0": box(-1.0, 1.0, FLOOR + 0.2, 0.4, 0.4, 0.6),  # 0.2 m up: set down
        "mirror_0": box(0.0, 1.7, 0.0, 0.5, 0.05, 0.7),
    }  # 0.3 m off the wall
    labels = {"chair_0": "chair", "stool_0": "stool", "mirror_0": "mirror"}
    room = np.array([[-2.0, -1.0], [2.0, -1.0], [2.0, 2.0], [-2.0, 2.0]])
    s = decide_supports(boxes, labels, FLOOR, room, max_move=0.3)
    assert s["chair_0"].support is None and np.allclose(s["chair_0"].correction, np.eye(4))
    assert s["stool_0"].support == "floor" and s["stool_0"].correction[2, 3] == pytest.approx(-0.2)
    assert s["mirror_0"].support == "wall" and s["mirror_0"].correction[0, 0] == 1.0  # moved, not scaled
    assert s["mirror_0"].correction[1, 3] == pytest.approx(2.0 - 1.725)


def test_a_mirror_hung_on_a_far_wall_stays_below_the_ceiling():
    from pipeline.physics.support import decide_supports

    mirror = box(0.0, 0.8, 0.3, 0.5, 0.05, 0.6)  # its top 0.9 m above the camera, 0.8 m away
    room = np.array([[-2.0, -1.0], [2.0, -1.0], [2.0, 3.0], [-2.0, 3.0]])
    ceiling_z = 2.7 + FLOOR  # 1.2 m above the camera
    s = decide_supports({"mirror_0": mirror}, {"mirror_0": "mirror"}, FLOOR, room, ceiling_z=ceiling_z)["mirror_0"]
    unit = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    hung = oriented_box_of_mesh(unit, s.correction @ affine_from_rts(np.eye(3), mirror.centre, mirror.extents))
    assert s.support == "wall" and hung.centre[1] + hung.extents[1] / 2 == pytest.approx(3.0, abs=1e-6)
    assert hung.centre[2] + hung.extents[2] / 2 <= ceiling_z + 1e-9  # scaled x1.33 at most, not x3.6


def test_a_mirror_at_a_slant_is_turned_flat_against_the_layout_wall():
    from pipeline.physics.support import decide_supports

    mirror = OrientedBox((0.3, 1.0, 0.3), (0.9, 0.05, 0.6), math.radians(35))  # 35 degrees off the wall
    room = np.array([[-2.0, -1.0], [2.0, -1.0], [2.0, 2.0], [-2.0, 2.0]])
    s = decide_supports({"mirror_0": mirror}, {"mirror_0": "mirror"}, FLOOR, room, ceiling_z=1.2)["mirror_0"]
    unit = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    T = affine_from_rts(yaw_matrix(mirror.yaw), mirror.centre, mirror.extents)
    hung = oriented_box_of_mesh(unit, s.correction @ T)
    assert s.support == "wall"
    assert abs(math.remainder(hung.yaw, math.pi / 2)) < 1e-6  # square to the wall y = 2
    corners = np.asarray(hung.footprint().exterior.coords)
    assert corners[:, 1].max() == pytest.approx(2.0, abs=1e-6)  # flush, nothing through it


def _corrected(b: OrientedBox, correction: np.ndarray) -> OrientedBox:
    unit = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return oriented_box_of_mesh(unit, correction @ affine_from_rts(yaw_matrix(b.yaw), b.centre, b.extents))


def test_a_standing_object_seen_against_a_wall_but_reaching_through_it_is_set_inside_against_it():
    """Without depth, an object whose front is in the room but whose back reaches through
    the wall behind it (it is seen in front of that wall) is set against the wall: an
    against-wall label turned with its width along the wall, the side across the wall
    shrunk about the front within the label's range, then moved the rest of the way,
    however far that is. With measured depth, or with its front beyond the wall too
    (the layout is in doubt there), it is left where it is."""
    from pipeline.physics.support import decide_supports
    from pipeline.priors.sizes import size_range

    room = np.array([[-2.0, -2.0], [2.75, -2.0], [2.75, 2.0], [-2.0, 2.0]])
    bathtub = OrientedBox((2.66, -0.53, FLOOR + 0.35), (1.95, 0.97, 0.7), math.radians(92))  # 0.4 m through x = 2.75
    cabinet = OrientedBox((0.0, 1.8, FLOOR + 0.3), (2.0, 0.5, 0.6), math.radians(40))  # 0.63 m through y = 2
    chair = OrientedBox((0.0, -1.95, FLOOR + 0.45), (0.6, 0.6, 0.9), 0.0)  # a floor object 0.25 m through y = -2
    boxes = {"bathtub_0": bathtub, "tv_cabinet_0": cabinet, "chair_0": chair}
    labels = {"bathtub_0": "bathtub", "tv_cabinet_0": "tv cabinet", "chair_0": "chair"}
    s = decide_supports(boxes, labels, FLOOR, room)
    for name, wall_axis, wall in (("bathtub_0", 0, 2.75), ("tv_cabinet_0", 1, 2.0), ("chair_0", 1, -2.0)):
        before, after = boxes[name], _corrected(boxes[name], s[name].correction)
        assert s[name].support == "floor" and "through the wall" in s[name].reason
        reach = np.asarray(after.footprint().exterior.coords)[:4, wall_axis] * np.sign(wall)
        assert reach.max() == pytest.approx(abs(wall), abs=1e-6), name  # flush against it, inside
        assert not size_range(labels[name]).violations(np.asarray(after.extents)), name
        front = (np.asarray(before.footprint().exterior.coords)[:4, wall_axis] * np.sign(wall)).min()
        if name != "tv_cabinet_0":  # turned little or not at all: its front, what the image shows, stays
            assert reach.min() == pytest.approx(front, abs=0.05), name
        assert after.centre[2] == pytest.approx(before.centre[2])
    assert abs(math.remainder(_corrected(bathtub, s["bathtub_0"].correction).yaw, math.pi)) == pytest.approx(
        math.pi / 2, abs=1e-6
    )  # its width along the wall x = 2.75
    assert abs(math.remainder(_corrected(cabinet, s["tv_cabinet_0"].correction).yaw, math.pi)) < 1e-6
    measured = decide_supports(boxes, labels, FLOOR, room, max_move=0.3)
    assert all(np.allclose(measured[n].correction, np.eye(4)) for n in boxes)
    beyond = {"bathtub_0": OrientedBox((3.4, -0.53, FLOOR + 0.37), (1.95, 0.97, 0.74), math.radians(92))}
    assert np.allclose(decide_supports(beyond, labels, FLOOR, room)["bathtub_0"].correction, np.eye(4))
