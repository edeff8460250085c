"""Inputs: every format on a synthetic room gives the scene folder's instances, and every
bad input gives its documented warning or error (real files written and parsed back)."""

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from pipeline.cli import main
from pipeline.config import InputConfig
from pipeline.errors import Pano3DError
from pipeline.io import (
    box_region,
    decode_rle,
    encode_rle,
    load_depth,
    load_inputs,
    load_panorama,
    load_scene_folder,
    mask_box,
)
from pipeline.io.load import CLI_FLAGS
from pipeline.io.rle import counts_to_string, string_to_counts


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("room") / "scene"
    assert main(["synth", "--seed", "3", "--size", "256", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def ref(room):
    """The scene folder loaded as it is: the reference for every other format."""
    return load_scene_folder(room)


def write_rgb(path: Path, rgb: np.ndarray, *args) -> Path:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), *args)
    return path


def write_mask(path: Path, mask: np.ndarray) -> Path:
    Image.fromarray((np.asarray(mask) * 255).astype(np.uint8)).save(path)
    return path


def same_instances(a, b):
    assert [(i.name, i.label) for i in a] == [(i.name, i.label) for i in b]
    for x, y in zip(a, b):
        assert x.mask.dtype == bool and x.mask.shape == y.mask.shape and np.array_equal(x.mask, y.mask), x.name


def expect_error(fragments, fn, *args, **kwargs) -> str:
    """The call raises Pano3DError whose message holds every fragment (case-insensitive)."""
    with pytest.raises(Pano3DError) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    for f in fragments:
        assert f.lower() in msg.lower(), msg
    return msg


# --- the scene folder and each mask format --------------------------------------------


def test_scene_folder(room, ref):
    gt = json.loads((room / "gt.json").read_text())
    assert ref.panorama.rgb.shape == (256, 512, 3) and ref.panorama.rgb.dtype == np.uint8
    assert np.array_equal(ref.panorama.rgb, np.asarray(Image.open(room / "panoramas" / "pano.png")))
    assert ref.panorama.name == "pano"
    assert np.array_equal(ref.panorama.depth, np.load(room / "depth" / "pano.npy"), equal_nan=True)
    assert ref.camera_height == gt["camera_height"] and ref.gt == gt
    by_name = {i["name"]: i for i in gt["instances"]}
    assert sorted(by_name) == [i.name for i in ref.instances]
    for inst in ref.instances:
        assert inst.label == by_name[inst.name]["label"]  # "bathroom_cabinet_0" -> "bathroom cabinet"
        assert inst.mask.sum() == by_name[inst.name]["visible_pixels"]
    assert ref.warnings == [] and ref.skipped == []


def test_mask_folder_and_bytes(room, ref):
    pano = room / "panoramas" / "pano.png"
    same_instances(load_inputs(pano, masks=room / "masks" / "pano").instances, ref.instances)
    upload = load_inputs(pano.read_bytes(), masks=room / "masks" / "pano")
    same_instances(upload.instances, ref.instances)
    assert upload.panorama.source == "upload" and np.array_equal(upload.panorama.rgb, ref.panorama.rgb)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_label_map_with_named_labels(tmp_path, room, ref, dtype):
    ids = np.zeros((256, 512), dtype)
    labels = {}
    for k, inst in enumerate(ref.instances):
        key = k + 1 if dtype == np.uint8 else 1000 + k  # 16-bit ids above 255
        ids[inst.mask] = key
        labels[str(key)] = {"name": inst.name, "label": inst.label}
    Image.fromarray(ids).save(tmp_path / "ids.png")
    (tmp_path / "labels.json").write_text(json.dumps(labels))
    got = load_inputs(room / "panoramas" / "pano.png", label_map=tmp_path / "ids.png", labels=tmp_path / "labels.json")
    same_instances(got.instances, ref.instances)
    assert got.warnings == []


def test_label_map_with_plain_labels_and_without(tmp_path, room, ref):
    ids = np.zeros((256, 512), np.uint8)
    for k, inst in enumerate(ref.instances):
        ids[inst.mask] = k + 1
    Image.fromarray(ids).save(tmp_path / "ids.png")
    (tmp_path / "labels.json").write_text(json.dumps({str(k + 1): i.label for k, i in enumerate(ref.instances)}))
    pano = room / "panoramas" / "pano.png"
    # plain labels: names <label>_<k> per label in id order, which is the generator's scheme
    same_instances(
        load_inputs(pano, label_map=tmp_path / "ids.png", labels=tmp_path / "labels.json").instances, ref.instances
    )
    bare = load_inputs(pano, label_map=tmp_path / "ids.png").instances
    assert [(i.name, i.label) for i in bare] == [(f"object_{k + 1}", "object") for k in range(len(ref.instances))]
    assert all(np.array_equal(a.mask, b.mask) for a, b in zip(bare, ref.instances))
    # a palette PNG keeps its indices (Pillow), and ids missing from / extra in the JSON are reported
    Image.fromarray(ids).convert("P").save(tmp_path / "pal.png")
    (tmp_path / "part.json").write_text(json.dumps({"1": ref.instances[0].label, "99": "ghost"}))
    part = load_inputs(pano, label_map=tmp_path / "pal.png", labels=tmp_path / "part.json")
    assert part.instances[0].label == ref.instances[0].label and part.instances[1].name == "object_2"
    assert any("99" in w for w in part.warnings) and any("no entry" in w for w in part.warnings)


def test_label_map_errors(tmp_path, room):
    pano = room / "panoramas" / "pano.png"
    colour = np.zeros((256, 512, 3), np.uint8)
    colour[10:50, 10:50] = (255, 0, 0)
    colour[60:90, 10:50] = (0, 255, 0)
    Image.fromarray(colour).save(tmp_path / "colour.png")
    expect_error(["colour", "single-channel"], load_inputs, pano, label_map=tmp_path / "colour.png")
    Image.fromarray(np.zeros((256, 512), np.uint8)).save(tmp_path / "zero.png")
    expect_error(["no instance", "id"], load_inputs, pano, label_map=tmp_path / "zero.png")
    ids = np.zeros((256, 512), np.uint8)
    ids[10:50, 10:50] = 1
    Image.fromarray(ids).save(tmp_path / "ids.png")
    for bad in ({"one": "chair"}, {"1": 5}, {"1": {"colour": "red"}}, ["chair"]):
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        expect_error(["labels JSON"], load_inputs, pano, label_map=tmp_path / "ids.png", labels=tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text("{1: chair")
    expect_error(["not valid JSON"], load_inputs, pano, label_map=tmp_path / "ids.png", labels=tmp_path / "broken.json")


def test_coco_annotations_file(tmp_path, room, ref):
    anns, cats = [], {}
    for k, inst in enumerate(ref.instances):
        cid = cats.setdefault(inst.label, len(cats) + 1)
        anns.append(
            {
                "id": k + 1,
                "image_id": 7,
                "category_id": cid,
                "iscrowd": 0,
                "segmentation": encode_rle(inst.mask, compressed=k % 2 == 0),
            }
        )
    # another image's annotation in the same file: only the panorama's image is used
    anns.append({"id": 99, "image_id": 8, "category_id": 1, "segmentation": encode_rle(ref.instances[0].mask)})
    coco = {
        "images": [
            {"id": 7, "file_name": "pano.png", "height": 256, "width": 512},
            {"id": 8, "file_name": "other.jpg", "height": 256, "width": 512},
        ],
        "annotations": anns,
        "categories": [{"id": v, "name": k} for k, v in cats.items()],
    }
    (tmp_path / "coco.json").write_text(json.dumps(coco))
    got = load_inputs(room / "panoramas" / "pano.png", coco=tmp_path / "coco.json")
    same_instances(got.instances, ref.instances)
    coco["images"][0]["file_name"] = "renamed.png"
    (tmp_path / "coco2.json").write_text(json.dumps(coco))
    expect_error(["2 images", "keep only"], load_inputs, room / "panoramas" / "pano.png", coco=tmp_path / "coco2.json")


def test_sam_records_with_names_and_list_counts(tmp_path, room, ref):
    records = [
        {"segmentation": encode_rle(i.mask, compressed=False), "name": i.name, "predicted_iou": 0.9}
        for i in ref.instances
    ]
    (tmp_path / "sam.json").write_text(json.dumps(records))
    same_instances(load_inputs(room / "panoramas" / "pano.png", coco=tmp_path / "sam.json").instances, ref.instances)
    anonymous = [{"segmentation": encode_rle(i.mask)} for i in ref.instances]
    (tmp_path / "anon.json").write_text(json.dumps(anonymous))
    got = load_inputs(room / "panoramas" / "pano.png", coco=tmp_path / "anon.json").instances
    assert [i.name for i in got] == [f"object_{k}" for k in range(len(ref.instances))]
    polygon = [{"segmentation": [[0, 0, 10, 0, 10, 10]]}]
    (tmp_path / "poly.json").write_text(json.dumps(polygon))
    expect_error(["polygon", "RLE"], load_inputs, room / "panoramas" / "pano.png", coco=tmp_path / "poly.json")


def test_boxes_format(tmp_path, room, ref):
    boxes = {i.name: list(mask_box(i.mask)) for i in ref.instances}
    (tmp_path / "boxes.json").write_text(json.dumps(boxes))
    got = load_inputs(room / "panoramas" / "pano.png", boxes=tmp_path / "boxes.json")
    assert [(i.name, i.label) for i in got.instances] == [(i.name, i.label) for i in ref.instances]
    for g, r in zip(got.instances, ref.instances):
        assert g.mask is None and g.box == tuple(boxes[g.name])
        assert not (r.mask & ~box_region(g.box, 256)).any()  # a mask's tight box holds all of it
    bad = {"chair": [10, 20, 10, 40]}
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    expect_error(["chair", "x0 != x1"], load_inputs, room / "panoramas" / "pano.png", boxes=tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text(json.dumps({"chair": [10, 20, 600, 40]}))
    expect_error(["outside the 512 x 256"], load_inputs, room / "panoramas" / "pano.png", boxes=tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text(json.dumps({"chair": [10, 20, 30]}))
    expect_error(["[x0, y0, x1, y1]"], load_inputs, room / "panoramas" / "pano.png", boxes=tmp_path / "bad.json")


def test_boxes_across_the_seam():
    H, W = 64, 128
    mask = np.zeros((H, W), bool)
    mask[20:30, 120:] = True
    mask[22:28, :5] = True
    x0, y0, x1, y1 = mask_box(mask)
    assert (x0, y0, x1, y1) == (120.0, 20.0, 5.0, 30.0)  # x0 > x1: wraps
    region = box_region((x0, y0, x1, y1), H)
    assert region[20:30, 120:].all() and region[20:30, :5].all() and region.sum() == 10 * 13
    assert not (mask & ~region).any()
    plain = np.zeros((H, W), bool)
    plain[5:9, 40:60] = True
    assert mask_box(plain) == (40.0, 5.0, 60.0, 9.0)
    assert mask_box(np.ones((H, W), bool)) == (0.0, 0.0, float(W), float(H))


# --- the panorama ---------------------------------------------------------------------


def test_panorama_formats(tmp_path, ref):
    rgb = ref.panorama.rgb
    assert np.array_equal(load_panorama(write_rgb(tmp_path / "p.png", rgb))[0].rgb, rgb)
    sixteen = rgb.astype(np.uint16) * 257
    got, warnings = load_panorama(write_rgb(tmp_path / "p16.png", sixteen))
    assert np.array_equal(got.rgb, rgb) and warnings == []
    jpeg, _ = load_panorama(write_rgb(tmp_path / "p.jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, 95]))
    webp, _ = load_panorama(write_rgb(tmp_path / "p.webp", rgb, [cv2.IMWRITE_WEBP_QUALITY, 101]))
    assert np.abs(jpeg.rgb.astype(int) - rgb).mean() < 4 and np.array_equal(webp.rgb, rgb)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    g, _ = load_panorama(tmp_path / "g.png")
    assert g.rgb.shape == (256, 512, 3) and np.array_equal(g.rgb[..., 1], grey)
    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)])
    rgba[:10, :10, 3] = 0
    Image.fromarray(rgba).save(tmp_path / "a.png")
    a, warnings = load_panorama(tmp_path / "a.png")
    assert np.array_equal(a.rgb, rgb) and any("alpha" in w for w in warnings)
    # float (HDR/EXR-like) input: linear light, sRGB-encoded
    cv2.imwrite(str(tmp_path / "lin.hdr"), np.full((64, 128, 3), 0.214, np.float32))
    lin, _ = load_panorama(tmp_path / "lin.hdr")
    assert abs(int(lin.rgb[0, 0, 0]) - 128) <= 2


def test_panorama_errors(tmp_path, ref):
    (tmp_path / "notes.png").write_text("this is not an image")
    expect_error(["not an image", "save it as PNG"], load_panorama, tmp_path / "notes.png")
    expect_error(["not an image"], load_panorama, b"\x00\x01garbage")
    expect_error(["does not exist"], load_panorama, tmp_path / "missing.png")
    wide = cv2.resize(ref.panorama.rgb, (768, 256))
    msg = expect_error(["768 x 256", "2:1", "512 x 256"], load_panorama, write_rgb(tmp_path / "wide.png", wide))
    assert "3.000:1" in msg
    (tmp_path / "d.exr").write_bytes(b"\x76\x2f\x31\x01" + b"\x00" * 64)
    expect_error(["EXR"], load_panorama, tmp_path / "d.exr")
    expect_error(["folder"], load_panorama, tmp_path)


def test_near_2to1_is_resampled_with_masks_and_boxes(tmp_path, ref):
    """A 1183 x 591 panorama (0.08 % off) becomes 1182 x 591; masks and boxes drawn on
    the file follow it."""
    rgb = cv2.resize(ref.panorama.rgb, (1183, 591), interpolation=cv2.INTER_LINEAR)
    pano = write_rgb(tmp_path / "odd.png", rgb)
    (tmp_path / "masks").mkdir()
    inst = max(ref.instances, key=lambda i: i.mask.sum())
    big = cv2.resize(inst.mask.astype(np.uint8), (1183, 591), interpolation=cv2.INTER_NEAREST).astype(bool)
    write_mask(tmp_path / "masks" / f"{inst.name}.png", big)
    got = load_inputs(pano, masks=tmp_path / "masks")
    assert got.panorama.rgb.shape == (591, 1182, 3)
    assert any("1183 x 591" in w and "resampled to 1182 x 591" in w for w in got.warnings)
    assert any("resized" in w and inst.name in w for w in got.warnings)
    assert got.instances[0].mask.shape == (591, 1182)
    x0, y0, x1, y1 = 100.0, 200.0, 1183.0, 300.0
    (tmp_path / "boxes.json").write_text(json.dumps({"sofa": [x0, y0, x1, y1]}))
    box = load_inputs(pano, boxes=tmp_path / "boxes.json").instances[0].box
    assert np.allclose(box, (x0 * 1182 / 1183, y0, 1182.0, y1))


def test_mask_of_another_size_is_resized(tmp_path, room, ref):
    small = tmp_path / "masks"
    small.mkdir()
    for inst in ref.instances:
        write_mask(small / f"{inst.name}.png", inst.mask[::2, ::2])
    got = load_inputs(room / "panoramas" / "pano.png", masks=small)
    assert any(f"{len(ref.instances)} mask(s) of 256 x 128 pixels resized" in w for w in got.warnings)
    for g, r in zip(got.instances, ref.instances):
        assert g.mask.shape == (256, 512)
        assert np.array_equal(
            g.mask,
            cv2.resize(r.mask[::2, ::2].astype(np.uint8), (512, 256), interpolation=cv2.INTER_NEAREST).astype(bool),
        )
    square = tmp_path / "square"
    square.mkdir()
    write_mask(square / "chair_0.png", np.ones((100, 100), bool))
    expect_error(
        ["100 x 100", "512 x 256", "whole panorama"], load_inputs, room / "panoramas" / "pano.png", masks=square
    )


def test_empty_and_tiny_masks_are_skipped(tmp_path, room, ref):
    masks = tmp_path / "masks"
    shutil.copytree(room / "masks" / "pano", masks)
    write_mask(masks / "ghost_0.png", np.zeros((256, 512), bool))
    tiny = np.zeros((256, 512), bool)
    tiny[100:105, 200:210] = True  # 50 px < 64
    write_mask(masks / "speck_0.png", tiny)
    (masks / "notes.txt").write_text("not a mask")
    got = load_inputs(room / "panoramas" / "pano.png", masks=masks)
    same_instances(got.instances, ref.instances)
    assert [name for name, _ in got.skipped] == ["ghost_0", "speck_0"]
    assert "0 pixel" in got.skipped[0][1] and "50 pixel" in got.skipped[1][1]
    assert sum("skipped" in w and "background" in w for w in got.warnings) == 2
    assert any("notes.txt" in w for w in got.warnings)
    looser = load_inputs(room / "panoramas" / "pano.png", masks=masks, config=InputConfig(min_mask_pixels=10))
    assert [n for n, _ in looser.skipped] == ["ghost_0"]


def test_too_many_instances(room):
    n = len(list((room / "masks" / "pano").iterdir()))
    expect_error(
        [f"{n} instances", "max_instances = 3", "e.g. inputs.max_instances=128"],
        load_inputs,
        room,
        config=InputConfig(max_instances=3),
    )


def test_names_sanitised_and_made_unique(tmp_path, room, ref):
    m = ref.instances[0].mask
    records = [
        {"segmentation": encode_rle(m), "name": "my chair #1"},
        {"segmentation": encode_rle(m), "name": "../../etc/passwd"},
        {"segmentation": encode_rle(m), "name": "lamp"},
        {"segmentation": encode_rle(m), "name": "LAMP"},
    ]
    (tmp_path / "sam.json").write_text(json.dumps(records))
    got = load_inputs(room / "panoramas" / "pano.png", coco=tmp_path / "sam.json")
    assert [i.name for i in got.instances] == ["my_chair_1", "etc_passwd", "lamp", "LAMP_2"]
    assert [i.label for i in got.instances] == ["my chair #1", "../../etc/passwd", "lamp", "LAMP"]
    assert any("renamed 'my chair #1' -> 'my_chair_1'" in w for w in got.warnings)
    assert any("'LAMP_2'" in w for w in got.warnings)


def test_mask_source_errors(tmp_path, room):
    pano = room / "panoramas" / "pano.png"
    expect_error(["--masks", "--boxes"], load_inputs, pano, names=CLI_FLAGS)
    expect_error(["give one of masks, label_map, coco or boxes"], load_inputs, pano)
    expect_error(["several", "exactly one"], load_inputs, pano, masks=room / "masks" / "pano", coco=tmp_path / "c.json")
    expect_error(["--label-map"], load_inputs, pano, labels=tmp_path / "l.json", names=CLI_FLAGS)
    expect_error(["add label_map or drop labels"], load_inputs, pano, labels=tmp_path / "l.json")
    expect_error(["does not exist"], load_inputs, tmp_path / "nothing.png", masks=room / "masks" / "pano")
    (tmp_path / "empty").mkdir()
    expect_error(["no PNG masks"], load_inputs, pano, masks=tmp_path / "empty")
    expect_error(["not a scene folder", "panoramas/"], load_inputs, tmp_path / "empty")


def test_scene_folder_variants(tmp_path, room, ref):
    scene = tmp_path / "scene"
    shutil.copytree(room, scene)
    shutil.copy(scene / "panoramas" / "pano.png", scene / "panoramas" / "zz_second.png")
    pose = np.eye(4)
    pose[0, 3] = 1.5
    (scene / "poses.json").write_text(json.dumps({"pano": pose.tolist()}))
    got = load_scene_folder(scene)
    same_instances(got.instances, ref.instances)
    assert any("2 panoramas" in w and "pano.png, alone" in w and "zz_second.png not used" in w for w in got.warnings)
    assert any("poses are ignored" in w for w in got.warnings)
    (scene / "poses.json").write_text(json.dumps({"pano": np.eye(4).tolist()}))
    # (a word match: the multi-view warning names pipeline.multiview.compose)
    assert not any(re.search(r"\bposes?\b", w) for w in load_scene_folder(scene).warnings)
    (scene / "poses.json").write_text(json.dumps({"pano": [[1, 0], [0, 1]]}))
    expect_error(["4x4"], load_scene_folder, scene)
    (scene / "poses.json").unlink()
    # another mask source replaces the folder's masks; the folder's gt and depth stay
    boxes = {i.name: list(mask_box(i.mask)) for i in ref.instances}
    (tmp_path / "boxes.json").write_text(json.dumps(boxes))
    with_boxes = load_inputs(scene, boxes=tmp_path / "boxes.json")
    assert all(i.mask is None for i in with_boxes.instances) and with_boxes.gt == ref.gt
    assert with_boxes.panorama.depth is not None and any("using boxes instead" in w for w in with_boxes.warnings)
    # depth PNG only (no .npy): millimetres
    (scene / "depth" / "pano.npy").unlink()
    png_depth = load_scene_folder(scene).panorama.depth
    assert np.nanmax(np.abs(png_depth - ref.panorama.depth)) <= 0.0005 + 1e-6
    shutil.rmtree(scene / "masks")
    # without masks/<view>/, the view's entry in boxes.json (keyed by view) gives the instances
    (scene / "boxes.json").write_text(json.dumps({"pano": boxes}))
    from_folder = load_scene_folder(scene)
    assert [(i.name, i.box) for i in from_folder.instances] == [(i.name, i.box) for i in with_boxes.instances]
    assert all(i.mask is None for i in from_folder.instances) and from_folder.gt == ref.gt
    (scene / "boxes.json").write_text(json.dumps(boxes))
    expect_error(["boxes.json", "keyed by view", '"pano"'], load_scene_folder, scene)
    (scene / "boxes.json").write_text(json.dumps({"pano": boxes, "elsewhere": boxes}))
    expect_error(["elsewhere", "views: pano, zz_second"], load_scene_folder, scene)
    (scene / "boxes.json").write_text(json.dumps({"zz_second": boxes}))
    expect_error(["no boxes.json entry for 'pano'"], load_scene_folder, scene)
    (scene / "boxes.json").unlink()
    # messages name the inputs as the caller does: keywords (the service's fields), or the CLI's flags
    msg = expect_error(["no masks/pano/", "masks, label_map, coco or boxes"], load_scene_folder, scene)
    assert "--" not in msg
    expect_error(["--masks, --label-map, --coco or --boxes"], load_inputs, scene, names=CLI_FLAGS)
    expect_error(["does not exist"], load_scene_folder, tmp_path / "nope")


# --- depth ----------------------------------------------------------------------------


def test_depth_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 9.0, (64, 128)).astype(np.float32)
    depth[:3] = np.nan
    np.save(tmp_path / "d.npy", depth)
    got, warnings = load_depth(tmp_path / "d.npy", (64, 128))
    assert got.dtype == np.float32 and np.array_equal(got, depth, equal_nan=True) and warnings == []
    mm = np.nan_to_num(np.round(depth * 1000), nan=0).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    got, _ = load_depth(tmp_path / "d.png", (64, 128))
    assert np.isnan(got[:3]).all() and np.nanmax(np.abs(got - depth)) <= 0.0005 + 1e-6
    np.save(tmp_path / "inf.npy", np.where(np.isnan(depth), np.inf, depth))
    assert np.isnan(load_depth(tmp_path / "inf.npy", (64, 128))[0][:3]).all()
    # another size of the same aspect: nearest, with a warning
    got, warnings = load_depth(tmp_path / "d.npy", (128, 256))
    assert got.shape == (128, 256) and np.array_equal(got[1::2, 1::2][3:], depth[3:]) and "resized" in warnings[0]


def test_depth_errors(tmp_path):
    np.save(tmp_path / "cube.npy", np.ones((64, 128, 3), np.float32))
    expect_error(["shape (64, 128, 3)", "(H, 2H)"], load_depth, tmp_path / "cube.npy", (64, 128))
    np.save(tmp_path / "square.npy", np.ones((64, 64), np.float32))
    expect_error(["64 x 64", "128 x 64"], load_depth, tmp_path / "square.npy", (64, 128))
    np.save(tmp_path / "int.npy", np.ones((64, 128), np.int32))
    expect_error(["int32", "float"], load_depth, tmp_path / "int.npy", (64, 128))
    np.save(tmp_path / "neg.npy", -np.ones((64, 128), np.float32))
    expect_error(["negative", "NaN"], load_depth, tmp_path / "neg.npy", (64, 128))
    cv2.imwrite(str(tmp_path / "eight.png"), np.ones((64, 128), np.uint8))
    expect_error(["uint8", "16-bit PNG"], load_depth, tmp_path / "eight.png", (64, 128))
    (tmp_path / "junk.npy").write_text("nope")
    expect_error(["not a readable .npy"], load_depth, tmp_path / "junk.npy", (64, 128))
    expect_error(["does not exist"], load_depth, tmp_path / "none.npy", (64, 128))


# --- run-length encoding --------------------------------------------------------------


def test_rle_round_trip():
    rng = np.random.default_rng(1)
    masks = [rng.random((37, 53)) < 0.3, np.ones((5, 4), bool), np.zeros((6, 9), bool)]
    big = np.zeros((300, 700), bool)
    big[10:290, 3:690] = True  # runs beyond 5-bit groups and negative deltas
    big[0, 0] = True
    masks.append(big)
    for m in masks:
        for compressed in (True, False):
            rle = encode_rle(m, compressed)
            assert isinstance(rle["counts"], str if compressed else list)
            assert np.array_equal(decode_rle(json.loads(json.dumps(rle))), m)
    counts = [0, 5, 100000, 3, 7, 1, 2**20, 12]
    assert string_to_counts(counts_to_string(counts)) == counts


def test_rle_matches_pycocotools():
    """A string pycocotools' mask.encode wrote for this mask (column-major, delta + 5-bit)."""
    m = np.zeros((40, 80), bool)
    m[5:30, 10:70] = True
    m[0, 0] = m[39, 79] = True
    m[12:14, :] = False
    golden = "01d<6^C9=" + "GC9=" * 58 + "GC9g<A"
    assert encode_rle(m)["counts"] == golden
    assert np.array_equal(decode_rle({"size": [40, 80], "counts": golden}), m)


def test_rle_errors():
    expect_error(["cover 10 pixels", "4 x 4"], decode_rle, {"size": [4, 4], "counts": [3, 7]})
    expect_error(["unreadable"], decode_rle, {"size": [4, 4], "counts": "0 \x7f"})
    expect_error(["[height, width]"], decode_rle, {"size": [4], "counts": [16]})
    expect_error(["polygon"], decode_rle, [[1, 2, 3, 4, 5, 6]])
