"""Background (issue 8): layout geometry and estimation, inpainting, background
Gaussians, the room mesh and their export, on rendered synthetic rooms with exact
ground truth (gt.json's room and the furniture-free render of the same room)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import trimesh
from shapely.geometry import Polygon
from test_export import SCHEMA, validate

from pipeline.assets import AssetLibrary
from pipeline.background.inpaint import inpaint, push_pull
from pipeline.background.layout import (
    box_layout,
    camera_height_from_priors,
    estimate_layout,
    layout_from_depth,
    occlusion_mask,
)
from pipeline.background.room_mesh import room_mesh
from pipeline.background.splats import background_gaussians, count_for_height, fibonacci_directions
from pipeline.background.surfaces import CEILING, FLOOR, WALL0, layout_depth, ray_lengths
from pipeline.commands.synth import scene_seed
from pipeline.config import ExportConfig, PipelineConfig
from pipeline.errors import Pano3DError
from pipeline.export import export_scene, read_ply, world_to_axes, write_ply
from pipeline.geometry.camera import EquirectCamera
from pipeline.geometry.gaussians import transform_gaussians
from pipeline.render.lighting import UNLIT
from pipeline.render.raycast import RayCaster
from pipeline.render.splat import render_gaussians
from pipeline.scene import Asset, Background, Instance, Layout, ObjectResult, Panorama, SceneInputs, SceneResult
from pipeline.stages.background import classical
from pipeline.stages.base import PipelineState, StageContext
from pipeline.synth.room import Room, room_meshes
from pipeline.synth.scene import ROOM_LIGHT, generate_scene, render_empty_room, write_scene

SIZE = 256
#: Rooms of `pano3d synth --seed 300`: a rectangle and two L-shapes with occluding corners.
ROOMS = (0, 6, 8)


def psnr(a: np.ndarray, b: np.ndarray, where: np.ndarray | None = None) -> float:
    d = a.astype(np.float64) - b.astype(np.float64)
    d = d[where] if where is not None else d
    return 10 * math.log10(255.0**2 / max(float((d**2).mean()), 1e-12))


def polygon_iou(a: np.ndarray, b: np.ndarray) -> float:
    pa, pb = Polygon(a), Polygon(b)
    return pa.intersection(pb).area / pa.union(pb).area


@pytest.fixture(scope="module")
def rooms():
    """(scene, masks, empty rgb, empty depth) per room."""
    out = []
    for i in ROOMS:
        scene = generate_scene(scene_seed(300, i), size=SIZE)
        masks = [scene.instance == k for k in range(len(scene.objects))]
        out.append((scene, masks, *render_empty_room(scene)))
    return out


def run_stage(scene, masks, **background) -> tuple[PipelineState, dict]:
    config = PipelineConfig(background={"backend": "classical", "gaussian_height": SIZE} | background)
    inputs = SceneInputs(
        Panorama(scene.rgb, depth=scene.depth),
        [Instance(p.name, p.label, mask=m) for p, m in zip(scene.objects, masks)],
    )
    state = PipelineState(inputs=inputs, depth=scene.depth, depth_source="given")
    ctx = StageContext("background", config, Path("."), None, lambda *a: None, lambda: None)
    return state, classical(state, ctx)


# --- layout geometry -------------------------------------------------------------------


def test_ray_lengths_of_a_box_room_are_exact():
    layout = Layout(1.5, 2.7, np.array([[-2.0, -1.0], [3.0, -1.0], [3.0, 4.0], [-2.0, 4.0]]), "test")
    dirs = np.array(
        [[0, 0, -1], [0, 0, 1], [0, 1, 0], [1, 0, 0], [0, -1, 0], [-1, 0, 0], [0, math.cos(0.3), -math.sin(0.3)]], float
    )
    t, surface = ray_lengths(layout, dirs)
    # Straight down and up, the four walls at the horizon, and a ray that meets the floor first.
    np.testing.assert_allclose(t[:6], [1.5, 1.2, 4.0, 3.0, 1.0, 2.0])
    assert t[6] == pytest.approx(min(1.5 / math.sin(0.3), 4.0 / math.cos(0.3)))
    assert surface[0] == FLOOR and surface[1] == CEILING and set(surface[2:6]) == {WALL0 + k for k in range(4)}
    depth, ids = layout_depth(layout, 64)
    assert depth.shape == (64, 128) and ids.shape == (64, 128)
    assert (ids[-1] == FLOOR).all() and (ids[0] == CEILING).all()
    with pytest.raises(Pano3DError, match="outside the layout"):
        ray_lengths(replace(layout, polygon=layout.polygon + [5.0, 0.0]), dirs)


def test_fibonacci_directions_are_uniform_on_the_sphere():
    n = count_for_height(128)
    assert n == round(256**2 / math.pi)
    d = fibonacci_directions(n)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    # Equal areas get equal counts: a polar cap of height 0.1 holds 5 % of the points.
    assert abs((d[:, 2] > 0.9).mean() - 0.05) < 0.002
    assert abs((d[:, 0] > 0).mean() - 0.5) < 0.01


def test_flat_regions_merge_without_holes_and_detail_does_not():
    H = 128
    layout = Layout(1.5, 2.6, np.array([[-3.0, -2.0], [4.0, -2.0], [4.0, 3.0], [-3.0, 3.0]]), "box")
    depth, surface = layout_depth(layout, H)
    # One flat colour per surface, and the same room with per-pixel noise on every surface.
    flat = np.array([[200, 180, 160], [240, 240, 240], [90, 120, 200], [150, 90, 60], [200, 200, 90], [60, 160, 90]])
    flat_rgb = flat[surface].astype(np.uint8)
    noisy_rgb = np.clip(flat_rgb + np.random.default_rng(0).normal(0, 20, flat_rgb.shape), 0, 255).astype(np.uint8)
    n = count_for_height(H)
    assert len(background_gaussians(flat_rgb, layout, height=H, merge_levels=0)) == n
    camera = EquirectCamera(np.eye(4), H)
    for levels in (1, 2):
        merged = background_gaussians(flat_rgb, layout, height=H, merge_levels=levels, merge_tolerance=0.02)
        # Most cells lie on one surface; those across an edge stay fine.
        assert n / 4**levels < len(merged) < 0.6 * n
        render = render_gaussians(merged, camera)
        assert render.alpha.min() > 0.95  # no holes where coarse and fine Gaussians meet
        unmerged = background_gaussians(flat_rgb, layout, height=H)
        # The fine Gaussians that stay are the unmerged ones, bit for bit.
        rows = {r.tobytes() for r in np.concatenate([unmerged.means, unmerged.log_scales, unmerged.sh_dc], 1)}
        kept = np.concatenate([merged.means, merged.log_scales, merged.sh_dc], 1)
        assert sum(r.tobytes() in rows for r in kept) > n / 4
        reference = render_gaussians(unmerged, camera)
        # Not drawn over the neighbouring surfaces (a floor disc sorted in front of a wall).
        assert psnr(render.rgb * 255, reference.rgb * 255) > 40.0
    # Noise far above the tolerance: nothing merges, the result is the unmerged one.
    assert len(background_gaussians(noisy_rgb, layout, height=H, merge_levels=2, merge_tolerance=0.02)) == n
    # A tolerance above any difference merges across the noise too.
    assert len(background_gaussians(noisy_rgb, layout, height=H, merge_levels=1, merge_tolerance=1.0)) < 0.6 * n


# --- layout estimation -----------------------------------------------------------------


def test_layout_is_estimated_on_synthetic_rooms(rooms):
    for scene, masks, _, _ in rooms:
        layout = estimate_layout(scene.rgb, masks, None, depth=scene.depth)
        assert layout.source == "estimate+depth"
        assert polygon_iou(layout.polygon, scene.room.polygon) > 0.85, scene.seed
        assert abs(layout.camera_height - scene.room.camera_height) < 0.10
        assert abs(layout.ceiling_height - scene.room.height) < 0.15
        assert Polygon(layout.polygon).exterior.is_ccw
    # Image only: the scale comes from the priors, the shape does not change.
    scene, masks, _, _ = rooms[0]
    image_only = estimate_layout(scene.rgb, masks)
    assert image_only.source == "estimate+priors"
    ratio = image_only.ceiling_height / image_only.camera_height - 1.0
    assert image_only.camera_height == pytest.approx(camera_height_from_priors(ratio))
    given = estimate_layout(scene.rgb, masks, scene.room.camera_height)
    scale = image_only.camera_height / given.camera_height
    assert polygon_iou(image_only.polygon / scale, given.polygon) > 0.99


def render_room(polygon: np.ndarray) -> np.ndarray:
    """An empty synthetic room of any floor polygon, as `generate_scene` renders rooms."""
    room = Room(polygon, 2.7, 1.5)
    parts = [(m, np.eye(4), k) for k, m in enumerate(room_meshes(room, np.random.default_rng(1)))]
    rgb = RayCaster(parts).render(EquirectCamera(np.eye(4), SIZE), supersample=2, light=ROOM_LIGHT).rgb
    return np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)


def test_layout_finds_the_yaw_and_general_polygons():
    c, s = math.cos(0.5), math.sin(0.5)
    rotated = np.array([[-2.0, -1.5], [3.0, -1.5], [3.0, 2.5], [-2.0, 2.5]]) @ np.array([[c, s], [-s, c]])
    layout = estimate_layout(render_room(rotated), [], 1.5)
    assert polygon_iou(layout.polygon, rotated) > 0.95 and len(layout.polygon) == 4
    angles = np.radians([290, 220, 150, 80, 0])  # a pentagon, counter-clockwise
    pentagon = np.stack([3.0 * np.sin(angles), 3.0 * np.cos(angles)], axis=1)
    general = estimate_layout(render_room(pentagon), [], 1.5, manhattan=False)
    assert polygon_iou(general.polygon, pentagon) > 0.95 and len(general.polygon) == 5


def test_layout_from_depth_and_box(rooms):
    scene, masks, _, _ = rooms[1]
    layout = layout_from_depth(scene.depth, masks)
    assert layout.source == "given"
    assert polygon_iou(layout.polygon, scene.room.polygon) > 0.9
    assert layout.camera_height == pytest.approx(scene.room.camera_height, abs=0.02)
    box = box_layout([np.array([[2.0, 2.0], [2.5, 3.0]])], 1.5)
    np.testing.assert_allclose(box.polygon, [[-1, -1], [2.8, -1], [2.8, 3.3], [-1, 3.3]])
    assert box.ceiling_height == pytest.approx(2.7)


def test_background_depth_matches_the_empty_room(rooms):
    for scene, masks, _, empty_depth in rooms:
        layout = estimate_layout(scene.rgb, masks, None, depth=scene.depth)
        depth, _ = layout_depth(layout, SIZE)
        assert np.median(np.abs(depth - empty_depth) / empty_depth) < 0.05


# --- inpainting ------------------------------------------------------------------------


def test_inpainting_wraps_across_the_seam():
    H = 64
    rgb = np.full((H, 2 * H, 3), 128, np.uint8)
    rgb[:, -30:] = (220, 40, 40)
    rgb[:, :30] = (40, 40, 220)
    hole = np.zeros((H, 2 * H), bool)
    hole[20:44, -8:] = hole[20:44, :8] = True
    for backend, surfaces in (("opencv", None), ("structured", np.zeros((H, 2 * H), int))):
        out = inpaint(rgb, hole, surfaces, backend=backend, height=H).astype(float)
        assert np.array_equal(out[~hole], rgb[~hole].astype(float)) or np.abs(out[~hole] - rgb[~hole]).max() <= 2
        # Filled from both sides: the two edges of the seam meet halfway, not red against blue.
        jump = np.abs(out[20:44, -1] - out[20:44, 0]).max()
        assert jump < 0.5 * 180, (backend, jump)


def test_push_pull_fills_from_known_pixels_only():
    img = np.zeros((32, 64, 3), np.float32)
    img[:, :32] = 100.0
    known = np.zeros((32, 64), bool)
    known[:, :16] = True
    filled = push_pull(img, known)
    np.testing.assert_allclose(filled, 100.0, atol=1e-3)


def test_inpainting_recovers_the_empty_room(rooms):
    for scene, masks, empty_rgb, _ in rooms:
        objects = np.any(masks, axis=0)
        hole = occlusion_mask(masks, scene.rgb.shape[:2])
        layout = estimate_layout(scene.rgb, masks, scene.room.camera_height)
        _, surfaces = layout_depth(layout, SIZE)
        structured = inpaint(scene.rgb, hole, surfaces)
        assert psnr(structured, empty_rgb, objects) > 18.0
        assert psnr(structured, empty_rgb, ~hole) > 40.0  # the rest of the panorama is untouched
    with pytest.raises(Pano3DError, match="needs the room layout"):
        inpaint(scene.rgb, hole, None, backend="structured")


# --- the stage, Gaussians, mesh, export ------------------------------------------------


@pytest.fixture(scope="module")
def staged(rooms):
    scene, masks, _, _ = rooms[0]
    state, delta = run_stage(scene, masks)
    return scene, masks, state, delta


def test_stage_fills_the_background(staged):
    scene, _, state, delta = staged
    bg = delta["background"]
    assert bg.inpainted.shape == scene.rgb.shape and bg.layout.source == "estimate+depth"
    # Flat walls, floor and ceiling merge (background.merge_levels 1): between a quarter
    # and all of one Gaussian per direction.
    assert count_for_height(SIZE) / 4 < len(bg.gaussians) < count_for_height(SIZE) and bg.mesh is not None
    assert delta["camera_height"] == pytest.approx(scene.room.camera_height, abs=0.05)
    assert "inputs" not in delta  # no warnings


def test_background_ply_reproduces_the_inpainted_panorama(staged, tmp_path):
    _, _, _, delta = staged
    bg = delta["background"]
    back = read_ply(write_ply(bg.gaussians, tmp_path / "background.ply", "y-up"))
    world = transform_gaussians(back, world_to_axes("y-up").T)
    render = render_gaussians(world, EquirectCamera(np.eye(4), SIZE))
    assert render.alpha.min() > 0.95
    assert psnr(np.clip(np.round(render.rgb * 255), 0, 255), bg.inpainted) >= 25.0


def test_stage_reuses_a_layout_and_falls_back_to_a_box(rooms):
    scene, masks, _, _ = rooms[0]
    mine = Layout(1.5, 2.6, np.array([[-3.0, -3.0], [3.0, -3.0], [3.0, 3.0], [-3.0, 3.0]]), "align")
    config = PipelineConfig(background={"backend": "classical", "gaussian_height": 64, "room_mesh": False})
    ctx = StageContext("background", config, Path("."), None, lambda *a: None, lambda: None)
    state = PipelineState(inputs=SceneInputs(Panorama(scene.rgb), []), background=Background(layout=mine))
    assert classical(state, ctx)["background"].layout is mine
    blank = np.full((64, 128, 3), 128, np.uint8)
    state = PipelineState(inputs=SceneInputs(Panorama(blank), [], warnings=["earlier"]))
    delta = classical(state, ctx)
    assert delta["background"].layout.source == "box"
    assert delta["inputs"].warnings[0] == "earlier" and "using a box" in delta["inputs"].warnings[1]
    config.background.layout = "given"
    with pytest.raises(Pano3DError, match="needs a depth map"):
        classical(state, ctx)


def test_room_mesh_shows_the_panorama_from_its_centre(staged):
    _, _, _, delta = staged
    bg = delta["background"]
    mesh = bg.mesh
    render = RayCaster(mesh).render(EquirectCamera(np.eye(4), SIZE), light=UNLIT)
    assert render.mask.all()
    assert psnr(np.round(render.albedo * 255), bg.inpainted) > 35.0
    depth, _ = layout_depth(bg.layout, SIZE)
    assert np.median(np.abs(render.depth - depth) / depth) < 0.01
    # Every face looks at the camera: glTF draws one side only.
    centres = mesh.triangles_center
    assert (np.einsum("ij,ij->i", mesh.face_normals, centres) < 0).all()
    assert np.allclose(room_mesh(bg.layout, bg.inpainted).vertices, mesh.vertices)


@pytest.fixture(scope="module")
def exported(staged, tmp_path_factory):
    scene, masks, state, delta = staged
    lib = AssetLibrary.default()
    objects = []
    for p in scene.objects:
        obj = ObjectResult(p.name, p.label, asset=Asset(f"library:{p.asset}", lib.load(p.asset)))
        obj.place("align", p.T)
        objects.append(obj)
    result = SceneResult(objects, delta["background"], delta["camera_height"])
    inputs = SceneInputs(Panorama(scene.rgb), [Instance(p.name, p.label, mask=m) for p, m in zip(scene.objects, masks)])
    out = tmp_path_factory.mktemp("background-export")
    return result, out, export_scene(result, inputs, out, ExportConfig(object_gaussians_per_pixel=1.0))


def test_export_writes_background_files_and_layout(exported):
    result, out, files = exported
    for name in ("scene.ply", "scene.glb", "preview/background.png", "preview/novel_view.png"):
        assert name in files
    assert len(read_ply(out / "scene.ply")) > len(result.background.gaussians)
    doc = json.loads((out / "transforms.json").read_text())
    jsonschema.Draft202012Validator(SCHEMA).validate(doc)
    assert doc["scene_ply"]["background"] == [0, len(result.background.gaussians)]
    layout = doc["layout"]
    assert layout["source"] == "estimate+depth"
    np.testing.assert_allclose(layout["polygon"], result.background.layout.polygon, atol=1e-9)
    assert layout["camera_height"] == pytest.approx(result.background.layout.camera_height)
    assert layout["ceiling_height"] == pytest.approx(result.background.layout.ceiling_height)


def test_scene_glb_room_node_renders_the_panorama_and_validates(exported):
    result, out, _ = exported
    assert validate(out / "scene.glb")["issues"]["numErrors"] == 0
    loaded = trimesh.load(out / "scene.glb", process=False)
    matrix, name = loaded.graph["room"]
    room = loaded.geometry[name].copy()
    # glTF axes back to the world frame: C^-1 (the node matrix is the identity).
    room.apply_transform(np.linalg.inv(world_to_axes("y-up")) @ matrix)
    render = RayCaster(room).render(EquirectCamera(np.eye(4), SIZE), light=UNLIT)
    assert psnr(np.round(render.albedo * 255), result.background.inpainted) > 30.0


def test_empty_room_render_is_the_room_without_furniture(rooms, tmp_path):
    scene, masks, empty_rgb, empty_depth = rooms[0]
    clear = ~occlusion_mask(masks, scene.rgb.shape[:2], 0.02)
    assert np.abs(empty_rgb[clear].astype(int) - scene.rgb[clear]).max() <= 1
    np.testing.assert_allclose(empty_depth[clear], scene.depth[clear], rtol=1e-5)
    # The option adds files and changes none of the others.
    plain, full = write_scene(scene, tmp_path / "plain"), write_scene(scene, tmp_path / "full", empty_room=True)
    for path in plain.rglob("*"):
        if path.is_file():
            assert path.read_bytes() == (full / path.relative_to(plain)).read_bytes(), path
    assert np.array_equal(np.load(full / "empty" / "depth.npy"), empty_depth)
