"""Upright panoramas (issue 18): the camera tilt from the panorama's vertical lines,
levelling the panorama, depth, masks and boxes before any stage, pole caps, and
`pano3d synth --roll --pitch`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from pipeline.cli import main
from pipeline.commands.synth import scene_seed
from pipeline.config import SegmentConfig
from pipeline.geometry.upright import (
    LEVEL_MIN_DEG,
    estimate_tilt,
    level,
    pole_caps,
    tilt_rotation,
    upright_inputs,
)
from pipeline.io.boxes import box_region, mask_box
from pipeline.scene import Instance, Panorama, SceneInputs
from pipeline.stages.segment import segment
from pipeline.synth.scene import generate_scene

SIZE = 256
SEED = scene_seed(300, 0)


@pytest.fixture(scope="module")
def level_twin():
    return generate_scene(SEED, n_objects=4, size=SIZE)


@pytest.fixture(scope="module")
def tilted():
    return generate_scene(SEED, n_objects=4, size=SIZE, roll=8.0, pitch=-5.0)


def test_tilt_rotation_frames():
    C = tilt_rotation(0.0, 10.0)
    np.testing.assert_allclose(C @ [0, 1, 0], [0, math.cos(0.1745), math.sin(0.1745)], atol=1e-3)  # looks up
    C = tilt_rotation(10.0, 0.0)
    assert (C @ [1, 0, 0])[2] < 0  # roll dips +X


@pytest.mark.parametrize("roll, pitch", [(15.0, 0.0), (0.0, -15.0), (-11.0, 9.0)])
def test_tilt_is_recovered_within_a_degree(roll, pitch):
    scene = generate_scene(scene_seed(300, 6), n_objects=4, size=SIZE, roll=roll, pitch=pitch)
    tilt = estimate_tilt(scene.rgb)
    assert tilt is not None
    assert abs(tilt.roll_deg - roll) < 1.0 and abs(tilt.pitch_deg - pitch) < 1.0, (tilt, roll, pitch)


def test_a_level_room_reads_level(level_twin):
    tilt = estimate_tilt(level_twin.rgb)
    assert tilt is not None and tilt.degrees < LEVEL_MIN_DEG
    inputs = upright_inputs(SceneInputs(Panorama(level_twin.rgb), []))
    assert inputs.upright["applied"] is False and inputs.panorama.rgb is level_twin.rgb and not inputs.warnings


def test_levelling_a_tilted_room_gives_its_level_twin(level_twin, tilted):
    assert [p.name for p in tilted.objects] == [p.name for p in level_twin.objects]
    masks = [tilted.instance == k for k in range(len(tilted.objects))]
    box = (100.0, 150.0, 180.0, 200.0)
    inputs = SceneInputs(
        Panorama(tilted.rgb, depth=tilted.depth),
        [Instance(p.name, p.label, mask=m) for p, m in zip(tilted.objects, masks)]
        + [Instance("boxed", "chair", box=box)],
    )
    up = upright_inputs(inputs)
    rec = up.upright
    assert rec["applied"] and abs(rec["roll_deg"] - 8.0) < 1.0 and abs(rec["pitch_deg"] + 5.0) < 1.0
    assert any("tilted by" in w for w in up.warnings)
    # Away from edges the levelled panorama, depth and masks are the level twin's.
    rgb_err = np.abs(up.panorama.rgb.astype(float) - level_twin.rgb.astype(float)).mean(axis=-1)
    assert np.median(rgb_err) < 4.0
    ok = np.isfinite(up.panorama.depth) & np.isfinite(level_twin.depth)
    assert np.median(np.abs(up.panorama.depth[ok] - level_twin.depth[ok])) < 0.02
    for k, inst in enumerate(up.instances[:-1]):
        twin = level_twin.instance == k
        iou = (inst.mask & twin).sum() / max((inst.mask | twin).sum(), 1)
        assert inst.mask.dtype == bool and iou > 0.8, (inst.name, iou)
    # A box prompt keeps its box as drawn; its pixels are levelled with the panorama.
    boxed = up.instances[-1]
    assert boxed.box == box and boxed.mask is None
    R = tilt_rotation(rec["roll_deg"], rec["pitch_deg"])
    np.testing.assert_array_equal(boxed.region, level(box_region(box, SIZE), R, "nearest"))
    off = upright_inputs(inputs, enabled=False)
    assert off.upright["applied"] is False and off.panorama.rgb is tilted.rgb


def test_box_prompts_on_a_steeply_tilted_panorama_segment_as_on_the_level_one():
    """Boxes drawn on a panorama pitched 30 degrees down, around objects low in the view:
    their levelled pixels (not a box around a levelled outline, which near the nadir
    takes in much of the floor) give GrabCut masks that match the level twin's objects."""
    seed = scene_seed(300, 2)
    twin = generate_scene(seed, n_objects=4, size=SIZE)
    steep = generate_scene(seed, n_objects=4, size=SIZE, roll=0.0, pitch=-30.0)
    prompts = [Instance(p.name, p.label, box=mask_box(steep.instance == k)) for k, p in enumerate(steep.objects)]
    up = upright_inputs(SceneInputs(Panorama(steep.rgb), prompts))
    assert up.upright["applied"] and abs(up.upright["pitch_deg"] + 30.0) < 1.0
    done = segment(up.panorama, up.instances, SegmentConfig())
    ious = [
        float((d.mask & (twin.instance == k)).sum() / (d.mask | (twin.instance == k)).sum()) for k, d in enumerate(done)
    ]
    assert min(ious) > 0.8, ious


def test_level_then_tilt_back_is_the_identity():
    rng = np.random.default_rng(0)
    img = np.kron(rng.integers(0, 255, (16, 32, 3)), np.ones((8, 8, 1))).astype(np.uint8)
    R = tilt_rotation(7.0, -4.0)
    back = level(level(img, R), R.T)
    band = slice(32, 96)  # away from the poles
    assert np.median(np.abs(back[band].astype(float) - img[band].astype(float))) < 2.0


def test_pole_caps_are_found_and_void():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 255, (128, 256, 3)).astype(np.uint8)
    assert pole_caps(img) == (0, 0)
    img[:17] = 0
    img[-12:] = 0
    assert pole_caps(img) == (17, 12)
    inputs = upright_inputs(SceneInputs(Panorama(img), []))
    assert inputs.upright["pole_caps"] == [17, 12]
    assert (
        inputs.panorama.void[:17].all() and inputs.panorama.void[-12:].all() and not inputs.panorama.void[17:-12].any()
    )


def test_synth_cli_renders_a_tilted_camera(tmp_path):
    out = tmp_path / "tilted"
    assert (
        main(
            [
                "synth",
                "--seed",
                "3",
                "--objects",
                "2",
                "--size",
                "128",
                "--roll",
                "6",
                "--pitch",
                "-4",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    gt = json.loads((out / "gt.json").read_text())
    assert gt["camera_tilt"] == {"roll_deg": 6.0, "pitch_deg": -4.0}
    rgb = np.asarray(Image.open(out / "panoramas" / "pano.png").convert("RGB"))
    level_rgb = generate_scene(3, n_objects=2, size=128).rgb
    assert np.abs(rgb.astype(float) - level_rgb.astype(float)).mean() > 5.0  # not the level camera's
    assert main(["synth", "--seed", "3", "--pitch", "60", "--out", str(tmp_path / "x")]) != 0


def test_transforms_json_records_the_levelling(tilted):
    import jsonschema
    from test_export import SCHEMA

    from pipeline.export.transforms_file import transforms_document
    from pipeline.scene import Background, SceneResult

    up = upright_inputs(SceneInputs(Panorama(tilted.rgb), []))
    doc = transforms_document(SceneResult([], Background(), 1.5, upright=up.upright), "y-up")
    doc = json.loads(json.dumps(doc))
    jsonschema.Draft202012Validator(SCHEMA).validate(doc)
    assert doc["upright"]["applied"] is True and abs(doc["upright"]["roll_deg"] - 8.0) < 1.0
    np.testing.assert_allclose(
        doc["upright"]["rotation"], tilt_rotation(doc["upright"]["roll_deg"], doc["upright"]["pitch_deg"]), atol=1e-4
    )


def test_the_layout_ignores_black_pole_caps():
    """A room whose poles are black caps (as Stanford captures): read as floor and
    ceiling, their edges would pull both boundaries; as void they carry no evidence."""
    from shapely.geometry import Polygon
    from test_background import render_room

    from pipeline.background import room_layout

    rect = np.array([[-1.2, -1.0], [1.5, -1.0], [1.5, 1.3], [-1.2, 1.3]])  # a small room: boundaries near the poles
    rgb = render_room(rect).copy()
    cap = int(0.14 * rgb.shape[0])
    rgb[:cap] = 0
    rgb[-cap:] = 0
    up = upright_inputs(SceneInputs(Panorama(rgb), []))
    assert up.upright["pole_caps"] == [cap, cap]
    with_void = room_layout(up.panorama.rgb, [up.panorama.void], 1.5).layout
    iou = lambda p: Polygon(p).intersection(Polygon(rect)).area / Polygon(p).union(Polygon(rect)).area  # noqa: E731
    assert iou(with_void.polygon) > 0.85
