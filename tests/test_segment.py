"""Segment stage: GrabCut masks from box prompts on synthetic rooms, across the seam too."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline import registry
from pipeline.cli import main
from pipeline.config import PipelineConfig, SegmentConfig
from pipeline.io import load_inputs, load_scene_folder, mask_box
from pipeline.scene import Instance, ObjectResult, Panorama
from pipeline.segment.grabcut import grabcut_region, without_specks
from pipeline.stages.base import PipelineState, StageContext
from pipeline.stages.segment import run, segment

N_ROOMS = 10


@pytest.fixture(scope="module")
def rooms(tmp_path_factory) -> list[Path]:
    out = tmp_path_factory.mktemp("rooms")
    assert (
        main(["synth", "--count", str(N_ROOMS), "--seed", "0", "--size", "256", "--jobs", "2", "--out", str(out)]) == 0
    )
    return [out / f"scene_{i:04d}" for i in range(N_ROOMS)]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_grabcut_from_ground_truth_boxes(rooms, tmp_path):
    """Boxes from the ground-truth masks (wrapping across the seam where a mask does),
    through boxes.json and load_inputs, then segment: mean IoU >= 0.7."""
    ious, seam = [], []
    for k, room in enumerate(rooms):
        ref = load_scene_folder(room)
        boxes = {i.name: list(mask_box(i.mask)) for i in ref.instances}
        (tmp_path / f"boxes_{k}.json").write_text(json.dumps(boxes))
        prompts = load_inputs(room / "panoramas" / "pano.png", boxes=tmp_path / f"boxes_{k}.json")
        assert all(i.mask is None and i.box is not None for i in prompts.instances)
        done = segment(prompts.panorama, prompts.instances, SegmentConfig())
        for r, d in zip(ref.instances, done):
            assert d.name == r.name and d.mask.shape == (256, 512) and d.mask.dtype == bool
            ious.append(iou(d.mask, r.mask))
            if d.box[0] > d.box[2]:
                seam.append(ious[-1])
    mean = float(np.mean(ious))
    print(
        f"\nGrabCut box prompts: mean IoU {mean:.3f} over {len(ious)} objects in {N_ROOMS} rooms "
        f"(min {min(ious):.3f}); {len(seam)} boxes across the seam, mean IoU "
        f"{np.mean(seam) if seam else float('nan'):.3f}"
    )
    assert mean >= 0.7
    assert seam and min(seam) > 0.4


def test_box_across_the_seam(rooms):
    """Turning the panorama so an object straddles the seam gives (nearly) the same mask."""
    ref = load_scene_folder(rooms[0])
    target = max(ref.instances, key=lambda i: i.mask.sum())
    cols = np.flatnonzero(target.mask.any(axis=0))
    shift = -int(np.median(cols))  # the object's middle column goes to column 0
    rolled = Panorama(np.roll(ref.panorama.rgb, shift, axis=1))
    mask = np.roll(target.mask, shift, axis=1)
    box = mask_box(mask)
    assert box[0] > box[2] and mask[:, :5].any() and mask[:, -5:].any()
    across = segment(rolled, [Instance(target.name, target.label, None, box)], SegmentConfig())[0].mask
    straight = segment(
        ref.panorama, [Instance(target.name, target.label, None, mask_box(target.mask))], SegmentConfig()
    )[0].mask
    assert across[:, :5].any() and across[:, -5:].any()
    assert iou(across, mask) > 0.7
    assert abs(iou(across, mask) - iou(straight, target.mask)) < 0.05


def test_masks_pass_through_and_unknown_backend(rooms):
    ref = load_scene_folder(rooms[0])
    out = segment(ref.panorama, ref.instances, SegmentConfig())  # nothing to segment
    assert all(a is b for a, b in zip(out, ref.instances))
    prompt = [dataclasses.replace(ref.instances[0], mask=None, box=mask_box(ref.instances[0].mask))]
    assert segment(ref.panorama, prompt, SegmentConfig())[0].mask is not None
    assert prompt[0].mask is None  # inputs are not modified
    # The registry, the one place that knows the segment backends, refuses an unknown one.
    with pytest.raises(KeyError, match="no backend 'sam2' for stage 'segment'.*grabcut"):
        registry.get("segment", "sam2")


def test_stage_fails_only_the_object_it_cannot_segment(rooms, tmp_path):
    ref = load_scene_folder(rooms[0])
    good, other = ref.instances[:2]
    prompts = [
        dataclasses.replace(good, mask=None, box=mask_box(good.mask)),
        Instance("blank", "object", None, (2.0, 2.0, 14.0, 12.0)),  # the ceiling: nothing to find
        Instance("wide", "object", None, (0.0, 100.0, 300.0, 150.0)),  # 211 deg: no crop holds it
        other,
    ]
    inputs = dataclasses.replace(ref, instances=prompts)
    state = PipelineState(inputs=inputs, objects={i.name: ObjectResult(i.name, i.label) for i in prompts})
    config = PipelineConfig()
    ctx = StageContext("segment", config, tmp_path, None, lambda *a: None, lambda: None)
    delta = run(state, ctx)
    got = {i.name: i for i in delta["inputs"].instances}
    assert iou(got[good.name].mask, good.mask) > 0.5 and got[other.name] is other
    assert delta["objects"]["blank"].status == "failed"
    assert "draw a tighter box" in delta["objects"]["blank"].error
    assert delta["objects"]["wide"].status == "failed" and "split it" in delta["objects"]["wide"].error
    assert delta["objects"][good.name].status != "failed"
    assert run(dataclasses.replace(state, inputs=ref), ctx) == {}  # masks only: nothing to do


def test_grabcut_keeps_out_what_the_region_leaves_out():
    """A prompt region that does not fill its bounding rectangle (a levelled box is a
    trapezoid in its crop): a blue patch fills the rectangle around a red object, and the
    triangle the user marked holds the object and some of the patch. The patch outside
    the triangle is background, so the patch inside it is too: the mask is the object."""
    H, W = 256, 512
    jj, ii = np.mgrid[:H, :W] + 0.5
    u, v = (ii - 226) / 60, (jj - 98) / 60
    rectangle = (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
    triangle = rectangle & (v >= u)
    red = (u - 0.3) ** 2 + (v - 0.7) ** 2 < 0.2**2
    rgb = np.full((H, W, 3), 128, np.int64)
    rgb[rectangle] = (40, 60, 200)
    rgb[red] = (200, 40, 40)
    rgb = np.clip(rgb + np.random.default_rng(0).integers(-10, 10, rgb.shape), 0, 255).astype(np.uint8)
    mask = grabcut_region(rgb, triangle, SegmentConfig().iterations)
    assert not (mask & ~triangle).any()
    assert iou(mask, red) > 0.8


def test_specks_of_a_grabcut_mask_are_dropped_across_the_seam_too():
    """A few pixels of the object's colour apart from it are no part of the object (one
    such pixel low in the view would be a floor contact metres away)."""
    H, W = 128, 256
    mask = np.zeros((H, W), bool)
    mask[40:80, 100:140] = True  # the object
    mask[90, 60] = mask[91, 61] = True  # a speck
    mask[20:60, :10] = mask[20:60, -10:] = True  # a second object piece, across the seam
    out = without_specks(mask)
    assert not out[90, 60] and not out[91, 61]
    np.testing.assert_array_equal(out, mask & ~((np.arange(H)[:, None] >= 90) & (np.arange(W) < 70)))
