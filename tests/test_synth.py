import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from shapely.geometry import Point, Polygon

from pipeline.assets import AssetLibrary
from pipeline.cli import main
from pipeline.geometry.camera import EquirectCamera
from pipeline.geometry.equirect import direction_to_pixel
from pipeline.geometry.surface import sample_surface
from pipeline.geometry.transforms import transform_points
from pipeline.render.raycast import RayCaster
from pipeline.synth.layout import _footprint


def digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    assert main(["synth", "--count", "3", "--seed", "7", "--size", "256", "--out", str(out), "--jobs", "1"]) == 0
    return [out / f"scene_{i:04d}" for i in range(3)]


def test_same_seed_same_bytes(tmp_path, scenes):
    assert (
        main(["synth", "--count", "3", "--seed", "7", "--size", "256", "--out", str(tmp_path / "again"), "--jobs", "2"])
        == 0
    )
    for i, first in enumerate(scenes):
        assert digest(first) == digest(tmp_path / "again" / f"scene_{i:04d}")
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["synth", "--seed", "3", "--size", "128", "--room", "bedroom", "--out", str(a)]) == 0
    assert main(["synth", "--seed", "3", "--size", "128", "--room", "bedroom", "--out", str(b)]) == 0
    assert digest(a) == digest(b)
    assert main(["synth", "--seed", "4", "--size", "128", "--room", "bedroom", "--out", str(tmp_path / "c")]) == 0
    assert digest(a) != digest(tmp_path / "c")


def test_scene_folder_layout_and_depth(scenes):
    for scene in scenes:
        gt = json.loads((scene / "gt.json").read_text())
        assert (scene / "panoramas" / "pano.png").exists()
        pano = np.asarray(Image.open(scene / "panoramas" / "pano.png"))
        assert pano.shape == (256, 512, 3) and pano.dtype == np.uint8
        mm = np.asarray(Image.open(scene / "depth" / "pano.png"))
        assert mm.dtype == np.uint16
        m = np.load(scene / "depth" / "pano.npy")
        assert m.dtype == np.float32 and m.shape == (256, 512)
        assert np.all(np.isfinite(m)) and m.min() > 0  # the room encloses the camera
        assert np.abs(mm / 1000.0 - m).max() <= 0.0005 + 1e-6
        assert len(gt["instances"]) >= 1
        for inst in gt["instances"]:
            assert (scene / inst["mask"]).exists() and (scene / inst["amodal_mask"]).exists()
            assert inst["label"] == AssetLibrary.default().entry(inst["asset"]).label
            assert 0.0 <= inst["occluded_fraction"] <= 1.0


def test_masks_are_the_renderers_instance_ids(scenes):
    lib = AssetLibrary.default()
    for scene in scenes:
        gt = json.loads((scene / "gt.json").read_text())
        insts = gt["instances"]
        caster = RayCaster([(lib.load(i["asset"]), np.array(i["T"]), k) for k, i in enumerate(insts)])
        ids = caster.render(EquirectCamera(np.eye(4), 256)).instance
        for k, inst in enumerate(insts):
            mask = np.asarray(Image.open(scene / inst["mask"])) > 127
            assert inst["visible_pixels"] == int(mask.sum()) >= 200 * (256 / 512) ** 2
            # rounding of T in gt.json (1e-6) may flip a silhouette pixel; nothing more
            assert (mask != (ids == k)).sum() <= 2, inst["name"]
            amodal = np.asarray(Image.open(scene / inst["amodal_mask"])) > 127
            assert not (mask & ~amodal).any()


def test_objects_inside_room_without_overlap(scenes):
    for scene in scenes:
        gt = json.loads((scene / "gt.json").read_text())
        room = Polygon(gt["room"]["polygon"])
        floor, ceil = -gt["camera_height"], gt["room"]["height"] - gt["camera_height"]
        assert room.contains(Point(0, 0)) and room.exterior.distance(Point(0, 0)) >= 0.8 - 1e-6
        assert 2.4 <= gt["room"]["height"] <= 3.2 and 1.4 <= gt["camera_height"] <= 1.7
        boxes = []
        for inst in gt["instances"]:
            b = inst["box"]
            fp = _footprint(b["centre"][0], b["centre"][1], b["extents"][0], b["extents"][1], b["yaw"])
            z0, z1 = b["centre"][2] - b["extents"][2] / 2, b["centre"][2] + b["extents"][2] / 2
            assert room.buffer(1e-6).contains(fp), inst["name"]
            assert floor - 1e-6 <= z0 and z1 <= ceil + 1e-6
            assert fp.distance(Point(0, 0)) >= 0.6 - 1e-6
            boxes.append((inst, fp, z0, z1))
        for i, (a, fa, a0, a1) in enumerate(boxes):
            for b, fb, b0, b1 in boxes[i + 1 :]:
                stacked = a["support"] == b["name"] or b["support"] == a["name"]
                if fa.intersects(fb) and not stacked:
                    # footprints may only share floor space when one hangs above the other
                    assert a1 <= b0 + 1e-6 or b1 <= a0 + 1e-6, (a["name"], b["name"])
                    assert fa.intersection(fb).area < 1e-9 or a1 <= b0 + 1e-6 or b1 <= a0 + 1e-6


def test_ground_truth_reprojects_into_masks(scenes):
    """Independent check: gt surface points, moved by T and projected with the geometry
    core, land in their own mask wherever the depth test says they are visible.

    A point within a pixel of the silhouette may sit in a pixel whose centre ray just
    misses the object (the mask is sampled at pixel centres), so the mask is grown by
    one pixel; a frame or pose error would move whole objects by many pixels."""
    lib = AssetLibrary.default()
    for scene in scenes:
        gt = json.loads((scene / "gt.json").read_text())
        depth = np.load(scene / "depth" / "pano.npy")
        H = depth.shape[0]
        for inst in gt["instances"]:
            exact = np.asarray(Image.open(scene / inst["mask"])) > 127
            mask = cv2.dilate(exact.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            pts = transform_points(np.array(inst["T"]), sample_surface(lib.load(inst["asset"]), 2000, seed=0).points)
            u, v = direction_to_pixel(pts, H)
            ui = np.clip(u.astype(int), 0, 2 * H - 1)
            vi = np.clip(v.astype(int), 0, H - 1)
            r = np.linalg.norm(pts, axis=1)
            visible = r <= depth[vi, ui] + 0.01
            if visible.sum() < 20:
                continue
            share = mask[vi[visible], ui[visible]].mean()
            assert share >= 0.95, (scene.name, inst["name"], share)
            assert exact[vi[visible], ui[visible]].mean() >= 0.6, (scene.name, inst["name"])


def test_prompt_scene(tmp_path):
    out = tmp_path / "text"
    assert (
        main(
            [
                "synth",
                "--prompt",
                "a living room with a sofa, a coffee table, a tv and two armchairs",
                "--seed",
                "1",
                "--size",
                "256",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    gt = json.loads((out / "gt.json").read_text())
    labels = sorted(i["label"] for i in gt["instances"])
    assert labels == sorted(["sofa", "coffee table", "television", "armchair", "armchair"])
    assert gt["parsed"]["room_type"] == "living room" and gt["room_type"] == "living room"


def test_bad_arguments_are_clear(tmp_path, capsys):
    assert main(["synth", "--room", "garage", "--out", str(tmp_path / "x")]) == 1
    assert "unknown room type" in capsys.readouterr().err
    assert main(["synth", "--prompt", "   ", "--out", str(tmp_path / "y")]) == 1
    assert main(["synth", "--prompt", "flibber jabber", "--out", str(tmp_path / "z")]) == 1
