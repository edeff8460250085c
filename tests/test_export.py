"""Composition and export on a synthetic room with ground-truth placements: GLBs checked
by the Khronos validator and read back by trimesh, PLYs by the strict reader,
transforms.json by its JSON schema, previews as images."""

from __future__ import annotations

import json
import math
import shutil
import struct
import subprocess
from dataclasses import replace
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import trimesh
from PIL import Image
from trimesh.visual.material import PBRMaterial
from trimesh.visual.texture import TextureVisuals

from pipeline.assets import AssetLibrary
from pipeline.config import ExportConfig
from pipeline.errors import Pano3DError
from pipeline.export import (
    export_scene,
    gaussians_from_mesh,
    points_to_axes,
    read_ply,
    transform_from_axes,
    transform_to_axes,
    world_to_axes,
    write_ply,
    write_scene_glb,
)
from pipeline.export.previews import RENDER_HEIGHT, SceneCaster, mask_iou
from pipeline.export.scene_export import file_stems
from pipeline.export.splats import MIN_DISTANCE, gaussian_count, raise_degree, screen_density
from pipeline.geometry.camera import PinholeCamera
from pipeline.geometry.gaussians import sh_dc_to_rgb, transform_gaussians
from pipeline.geometry.transforms import affine_from_rts, quat_to_matrix, transform_points, yaw_matrix
from pipeline.preview import palette
from pipeline.render.mesh_gaussians import FOOTPRINT, OPACITY, THICKNESS
from pipeline.render.raycast import RayCaster
from pipeline.render.splat import render_gaussians
from pipeline.scene import Asset, Background, Instance, Layout, ObjectResult, Panorama, SceneInputs, SceneResult
from pipeline.synth.room import room_meshes
from pipeline.synth.scene import generate_scene

ROOT = Path(__file__).resolve().parents[1]
VALIDATOR = ROOT / "tools" / "gltf-validate"
SCHEMA = json.loads((ROOT / "docs" / "transforms.schema.json").read_text())
GLTF = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)  # (x, y, z) -> (x, z, -y)
FAILED = 2  # index of the object forced to fail
#: Object Gaussians per panorama pixel: about 3000 per m^2 at 2 m on the 128-row panorama.
PER_PIXEL = 8.0


# --- fixtures --------------------------------------------------------------------------


def textured_room(scene) -> trimesh.Trimesh:
    """The synthetic room's floor: a textured mesh (trimesh.util.concatenate would
    scramble the parts' textures, so one part stands for the room)."""
    return room_meshes(scene.room, np.random.default_rng(0))[0]


@pytest.fixture(scope="module")
def synth():
    scene = generate_scene(3, size=128)
    lib = AssetLibrary.default()
    objects = []
    for k, p in enumerate(scene.objects):
        obj = ObjectResult(p.name, p.label, asset=Asset(f"library:{p.asset}", lib.load(p.asset)))
        obj.place("align", p.T, fitness=0.8)
        obj.seconds = {"generate": 0.1, "align": 0.2}
        if k == FAILED:
            obj.fail("refine", "the optimiser diverged")
        objects.append(obj)
    room = textured_room(scene)
    background = raise_degree(gaussians_from_mesh(room, np.eye(4), 20.0, 500, seed=9), 3)
    rng = np.random.default_rng(0)
    background = replace(background, sh_rest=rng.normal(0, 0.1, background.sh_rest.shape))
    layout = Layout(scene.room.camera_height, scene.room.height, scene.room.polygon, "gt")
    result = SceneResult(objects, Background(layout=layout, gaussians=background, mesh=room), scene.room.camera_height)
    instances = [Instance(p.name, p.label, mask=scene.instance == k) for k, p in enumerate(scene.objects)]
    inputs = SceneInputs(Panorama(scene.rgb), instances, camera_height=scene.room.camera_height)
    return scene, result, inputs


@pytest.fixture(scope="module")
def exported(synth, tmp_path_factory):
    _, result, inputs = synth
    out = tmp_path_factory.mktemp("export")
    files = export_scene(result, inputs, out, ExportConfig(object_gaussians_per_pixel=PER_PIXEL, object_plys=True))
    return out, files


def placed(result: SceneResult) -> list[ObjectResult]:
    return [o for o in result.objects if o.status == "placed"]


def glb_json(path: Path) -> dict:
    """The JSON chunk of a GLB file (header: magic, version, length; chunk: length, type)."""
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert (magic, version, length) == (b"glTF", 2, len(data))
    chunk_length, chunk_type = struct.unpack_from("<I4s", data, 12)
    assert chunk_type == b"JSON"
    return json.loads(data[20 : 20 + chunk_length])


def on_surface(points: np.ndarray, triangles: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """For (N, 3) points and (F, 3, 3) triangles: the distance of each point to the
    nearest triangle that contains its projection (inf if none) and that triangle's index."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    n = np.cross(b - a, c - a)
    keep = np.linalg.norm(n, axis=1) > 1e-12  # degenerate faces hold no samples
    a, b, c, n = a[keep], b[keep], c[keep], n[keep]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    rel = points[:, None, :] - a[None]  # (N, F, 3)
    dist = np.abs(np.einsum("nfc,fc->nf", rel, n))
    e1, e2 = b - a, c - a
    d00, d01, d11 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    d20, d21 = np.einsum("nfc,fc->nf", rel, e1), np.einsum("nfc,fc->nf", rel, e2)
    den = d00 * d11 - d01**2
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    inside = (v >= -tol) & (w >= -tol) & (v + w <= 1 + tol)
    dist = np.where(inside, dist, np.inf)
    face = dist.argmin(axis=1)
    return dist[np.arange(len(points)), face], np.flatnonzero(keep)[face]


# --- axes ------------------------------------------------------------------------------


def test_axes_are_rotations_and_conjugation_matches_points():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(10, 3))
    np.testing.assert_array_equal(points_to_axes(p, "z-up"), p)
    np.testing.assert_allclose(points_to_axes(p, "y-up"), p @ GLTF[:3, :3].T)
    np.testing.assert_allclose(points_to_axes(p, "y-down"), points_to_axes(p, "y-up") * [-1, -1, 1])
    T = np.eye(4)
    T[:3, :3] = yaw_matrix(0.7) @ np.diag([0.5, 1.2, 2.0])
    T[:3, 3] = [1.0, -2.0, 0.3]
    for axes in ("y-up", "z-up", "y-down"):
        C = world_to_axes(axes)
        assert np.isclose(np.linalg.det(C[:3, :3]), 1.0)
        Te = transform_to_axes(T, axes)
        np.testing.assert_allclose(
            transform_points(Te, points_to_axes(p, axes)), points_to_axes(transform_points(T, p), axes)
        )
        np.testing.assert_allclose(transform_from_axes(Te, axes), T)
    with pytest.raises(Pano3DError, match="unknown export axes 'x-up'"):
        world_to_axes("x-up")


# --- GLB -------------------------------------------------------------------------------


def validate(path: Path) -> dict:
    if shutil.which("node") is None:
        pytest.skip("node is not installed: the Khronos glTF-Validator (tools/gltf-validate) needs Node.js")
    if not (VALIDATOR / "node_modules" / "gltf-validator").is_dir():
        pytest.fail("tools/gltf-validate/node_modules is missing: run `make install` (it runs npm install there)")
    run = subprocess.run(
        ["node", str(VALIDATOR / "validate.mjs"), str(path)], capture_output=True, text=True, timeout=60
    )
    assert run.returncode in (0, 1), run.stderr
    return json.loads(run.stdout)


def test_glbs_pass_the_khronos_validator(exported):
    out, files = exported
    glbs = [out / name for name in files if name.endswith(".glb")]
    assert len(glbs) == 1 + 7
    for path in glbs:
        report = validate(path)
        errors = [m for m in report["issues"]["messages"] if m["severity"] == 0]
        assert report["issues"]["numErrors"] == 0, (path.name, errors)
        assert report["issues"]["numWarnings"] == 0, (path.name, report["issues"]["messages"][:5])


def test_scene_glb_has_one_node_per_placed_object(synth, exported):
    _, result, _ = synth
    out, _ = exported
    scene = trimesh.load(out / "scene.glb", process=False)
    names = [o.name for o in placed(result)]
    assert sorted(scene.graph.nodes_geometry) == sorted(names + ["room"])
    assert result.objects[FAILED].name not in scene.graph.nodes
    edges = scene.graph.transforms.edge_data
    for obj in placed(result):
        matrix, geometry = scene.graph[obj.name]
        np.testing.assert_allclose(transform_from_axes(matrix, "y-up"), obj.T, atol=1e-12)
        np.testing.assert_allclose(matrix, GLTF @ obj.T @ GLTF.T, atol=1e-12)
        extras = edges[(scene.graph.base_frame, obj.name)]["metadata"]
        assert extras["label"] == obj.label and extras["instance"] == obj.name
        assert extras["asset"] == obj.asset.source
        np.testing.assert_allclose(np.array(extras["T_world"]), obj.T, atol=1e-12)
        assert extras["scores"] == {"align": {"fitness": 0.8}}
        assert extras["mask_iou"] == pytest.approx(obj.mask_iou)
        # World-space geometry in glTF axes = glTF view of T applied to the local mesh.
        world = transform_points(matrix, scene.geometry[geometry].vertices)
        expected = points_to_axes(transform_points(obj.T, obj.asset.mesh.vertices), "y-up")
        np.testing.assert_allclose(world, expected, atol=1e-6)
        # The node's own mesh is the local mesh in glTF axes (upright, centred on its pivot).
        np.testing.assert_allclose(
            scene.geometry[geometry].vertices, points_to_axes(obj.asset.mesh.vertices, "y-up"), atol=1e-6
        )


def test_every_material_is_explicit_and_non_metallic(synth, exported):
    _, result, _ = synth
    out, _ = exported
    gltf = glb_json(out / "scene.glb")
    materials = gltf["materials"]
    for mesh in gltf["meshes"]:
        for prim in mesh["primitives"]:
            assert "material" in prim, mesh["name"]
            pbr = materials[prim["material"]]["pbrMetallicRoughness"]
            assert pbr["metallicFactor"] == 0.0 and pbr["roughnessFactor"] == pytest.approx(0.9)
            if mesh["name"] != "room":
                assert "COLOR_0" in prim["attributes"]  # Kenney furniture: vertex colours kept
    room = next(m for m in gltf["meshes"] if m["name"] == "room")["primitives"][0]
    assert "baseColorTexture" in materials[room["material"]]["pbrMetallicRoughness"]  # texture kept
    assert "TEXCOORD_0" in room["attributes"]
    loaded = trimesh.load(out / "scene.glb", process=False)
    texture = loaded.geometry["room"].visual.material.baseColorTexture
    assert texture.size == result.background.mesh.visual.material.baseColorTexture.size


def test_object_glbs_use_the_same_node_convention(synth, exported):
    _, result, _ = synth
    out, files = exported
    for obj in placed(result):
        scene = trimesh.load(out / "objects" / f"{obj.name}.glb", process=False)
        assert list(scene.graph.nodes_geometry) == [obj.name]
        np.testing.assert_allclose(transform_from_axes(scene.graph[obj.name][0], "y-up"), obj.T, atol=1e-12)
    assert f"objects/{result.objects[FAILED].name}.glb" not in files


def test_face_coloured_and_uncoloured_meshes_get_materials(tmp_path):
    box = trimesh.creation.box()
    box.visual.face_colors = np.tile([[200, 10, 10, 255], [10, 200, 10, 255]], (6, 1))
    plain = trimesh.creation.icosphere(1)
    objects = []
    for name, mesh in (("box_0", box), ("ball_0", plain)):
        obj = ObjectResult(name, name[:-2], asset=Asset("upload:x", mesh))
        obj.place("align", np.diag([0.5, 0.5, 0.5, 1.0]))
        objects.append(obj)
    path = write_scene_glb(objects, tmp_path / "s.glb")
    assert validate(path)["issues"]["numErrors"] == 0
    gltf = glb_json(path)
    assert all(m["pbrMetallicRoughness"]["metallicFactor"] == 0.0 for m in gltf["materials"])
    loaded = trimesh.load(path, process=False)
    colors = loaded.geometry["box_0"].visual.vertex_attributes["color"]
    faces = loaded.geometry["box_0"].faces
    np.testing.assert_array_equal(colors[faces[:, 0]], box.visual.face_colors)  # each face keeps its colour


def test_bad_transforms_are_reported(tmp_path):
    obj = ObjectResult("chair_1", "chair", asset=Asset("upload:x", trimesh.creation.box()))
    obj.place("align", np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(Pano3DError, match="chair_1.*det <= 0"):
        write_scene_glb([obj], tmp_path / "s.glb")


# --- Gaussians from meshes -------------------------------------------------------------


def test_gaussians_lie_on_the_placed_surface_with_vertex_colours():
    mesh = AssetLibrary.default().load("chair")
    T = np.eye(4)
    T[:3, :3] = yaw_matrix(0.4) @ np.diag([0.6, 0.5, 0.9])
    T[:3, 3] = [1.0, 2.0, -1.2]
    g = gaussians_from_mesh(mesh, T, per_m2=400.0, max_n=300, seed=1)
    world = transform_points(T, mesh.vertices)
    area = trimesh.Trimesh(world, mesh.faces, process=False).area
    assert g.degree == 0 and len(g) == min(300, int(np.ceil(400.0 * area)))
    dist, face = on_surface(g.means, world[mesh.faces])
    assert dist.max() < 1e-6
    corner = mesh.visual.vertex_colors[mesh.faces[face]].astype(float) / 255.0  # (N, 3 corners, 4)
    uniform = np.all(corner == corner[:, :1], axis=(1, 2))
    assert uniform.mean() > 0.9
    np.testing.assert_allclose(sh_dc_to_rgb(g.sh_dc)[uniform], corner[uniform, 0, :3], atol=1e-5)
    # Flat discs: equal in-plane scales from the spacing, the thin axis along the face normal.
    spacing = np.sqrt(area / len(g))
    sigma = FOOTPRINT * spacing
    np.testing.assert_allclose(
        np.exp(g.log_scales), np.broadcast_to([sigma, sigma, THICKNESS * sigma], (len(g), 3)), rtol=1e-9
    )
    tri = world[mesh.faces[face]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    axis = quat_to_matrix(g.quats)[:, :, 2]
    np.testing.assert_allclose(np.abs(np.einsum("nc,nc->n", axis, normal)), 1.0, atol=1e-9)
    np.testing.assert_allclose(1 / (1 + np.exp(-g.opacity_logits)), OPACITY)


def test_gaussian_colours_follow_the_texture():
    # A unit quad with a 2 x 2 block texture; UV (0, 0) is the image's lower-left corner.
    image = np.zeros((64, 64, 3), np.uint8)
    blocks = {(0, 0): (255, 0, 0), (0, 1): (0, 255, 0), (1, 0): (0, 0, 255), (1, 1): (255, 255, 0)}
    for (row, col), rgb in blocks.items():
        image[row * 32 : (row + 1) * 32, col * 32 : (col + 1) * 32] = rgb
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    quad = trimesh.Trimesh(vertices, [[0, 1, 2], [0, 2, 3]], process=False)
    quad.visual = TextureVisuals(uv=vertices[:, :2], material=PBRMaterial(baseColorTexture=Image.fromarray(image)))
    g = gaussians_from_mesh(quad, np.eye(4), per_m2=2000.0, max_n=2000, seed=0)
    x, y = g.means[:, 0], g.means[:, 1]
    away = (np.abs(x - 0.5) > 0.05) & (np.abs(y - 0.5) > 0.05) & (x > 0.03) & (x < 0.97) & (y > 0.03) & (y < 0.97)
    row = (y < 0.5).astype(int)  # image rows count from the top, v from the bottom
    col = (x >= 0.5).astype(int)
    expected = np.array([blocks[(r, c)] for r, c in zip(row, col)]) / 255.0
    np.testing.assert_allclose(sh_dc_to_rgb(g.sh_dc)[away], expected[away], atol=1e-5)


def test_gaussian_count_is_capped():
    g = gaussians_from_mesh(trimesh.creation.box(), np.diag([10.0, 10.0, 10.0, 1.0]), per_m2=1000.0, max_n=123)
    assert len(g) == 123
    with pytest.raises(Pano3DError, match="without surface area"):
        gaussians_from_mesh(trimesh.Trimesh(np.zeros((3, 3)), [[0, 1, 2]]), np.eye(4), 10.0, 10)


# --- PLY outputs -----------------------------------------------------------------------


def test_plys_parse_and_lie_on_the_placed_meshes(synth, exported):
    _, result, _ = synth
    out, files = exported
    total = 0
    for obj in placed(result):
        g = read_ply(out / "objects" / f"{obj.name}.ply")
        assert g.degree == 0 and len(g) > 0
        total += len(g)
        world = g.means.astype(np.float64) @ GLTF[:3, :3]  # y-up file -> world axes (C^T p, row form)
        tri = transform_points(obj.T, obj.asset.mesh.vertices)[obj.asset.mesh.faces]
        dist, _ = on_surface(world[:200], tri, tol=1e-5)
        assert dist.max() < 1e-5  # float32 file precision at room scale
    scene = read_ply(out / "scene.ply")
    n_background = len(result.background.gaussians)
    assert scene.degree == 3 and len(scene) == total + n_background
    assert f"objects/{result.objects[FAILED].name}.ply" not in files
    assert "background.ply" not in files  # the background is scene.ply's first rows, not a second copy


def test_transforms_name_each_part_of_scene_ply(synth, exported, tmp_path):
    _, result, _ = synth
    out, _ = exported
    rows = json.loads((out / "transforms.json").read_text())["scene_ply"]
    scene = read_ply(out / "scene.ply")
    assert rows["count"] == len(scene) and rows["background"] == [0, len(result.background.gaussians)]
    assert list(rows["objects"]) == [o.name for o in placed(result)]
    spans = [rows["background"], *rows["objects"].values()]
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:])) and spans[-1][1] == len(scene)  # contiguous, in order
    alone = read_ply(write_ply(result.background.gaussians, tmp_path / "background.ply", "y-up"))
    np.testing.assert_array_equal(scene.means[: rows["background"][1]], alone.means)
    np.testing.assert_array_equal(scene.sh_rest[: rows["background"][1]], alone.sh_rest)
    for obj in placed(result):
        start, stop = rows["objects"][obj.name]
        own = read_ply(out / "objects" / f"{obj.name}.ply")  # the same object's file (object_plys)
        np.testing.assert_array_equal(scene.means[start:stop], own.means)


def test_by_default_object_gaussians_are_written_once_in_scene_ply(synth, exported, tmp_path):
    _, result, inputs = synth
    files = export_scene(result, inputs, tmp_path, ExportConfig(object_gaussians_per_pixel=PER_PIXEL, previews=False))
    assert not any(name.endswith(".ply") and name.startswith("objects/") for name in files)
    doc = json.loads((tmp_path / "transforms.json").read_text())
    assert all("ply" not in (e.get("files") or {}) for e in doc["objects"])
    out, _ = exported  # the same objects with object_plys: the same scene.ply
    assert (tmp_path / "scene.ply").read_bytes() == (out / "scene.ply").read_bytes()


def test_screen_density_follows_the_size_on_screen():
    box = trimesh.creation.box([0.5, 0.5, 0.5])

    def at(distance: float, height: int = 512) -> float:
        return screen_density(box, affine_from_rts(np.eye(3), [distance, 0.0, 0.0], [1.0, 1.0, 1.0]), height, 2.0)

    # A square metre at 2 m covers (512 / (2 pi))^2 pixels of a 512-row panorama.
    assert at(2.0) == pytest.approx(2.0 * (512 / (2.0 * math.pi)) ** 2)
    assert at(4.0) == pytest.approx(at(2.0) / 4) and at(2.0, 1024) == pytest.approx(4 * at(2.0))
    assert at(0.01) == at(MIN_DISTANCE)


def test_the_scene_budget_thins_every_sampled_object_alike(synth, exported, tmp_path):
    _, result, inputs = synth
    out, _ = exported
    own = {o.name: len(read_ply(out / "objects" / f"{o.name}.ply")) for o in placed(result)}
    for o in placed(result):  # within the budget: each object's own count (area x density, capped)
        density = screen_density(o.asset.mesh, o.T, inputs.panorama.height, PER_PIXEL)
        assert own[o.name] == gaussian_count(o.asset.mesh, o.T, density, ExportConfig().max_object_gaussians)
    total = sum(own.values())
    budget = total // 3
    export_scene(
        result,
        inputs,
        tmp_path,
        ExportConfig(
            object_gaussians_per_pixel=PER_PIXEL, max_scene_gaussians=budget, previews=False, object_plys=True
        ),
    )
    thinned = {name: len(read_ply(tmp_path / "objects" / f"{name}.ply")) for name in own}
    assert budget - len(own) <= sum(thinned.values()) <= budget
    for name, n in own.items():
        assert abs(thinned[name] - n * budget / total) <= 1


def test_object_plys_render_like_their_meshes(synth, exported):
    """Each object's PLY, read back, turned to world axes and rasterized, covers the
    mesh's ray-cast silhouette with the mesh's colours (close-up pinhole views)."""
    _, result, _ = synth
    out, _ = exported
    for obj in placed(result)[:2]:
        g = transform_gaussians(read_ply(out / "objects" / f"{obj.name}.ply"), world_to_axes("y-up").T)
        centre = obj.T[:3, 3]
        lon = math.degrees(math.atan2(centre[0], centre[1]))
        lat = math.degrees(math.atan2(centre[2], math.hypot(centre[0], centre[1])))
        size = np.linalg.norm(obj.T[:3, :3], axis=0).max()
        camera = PinholeCamera.look(
            lon, lat, min(100.0, 2 * math.degrees(math.atan2(size, np.linalg.norm(centre)))), 96
        )
        splat = render_gaussians(g, camera)
        mesh = RayCaster([(obj.asset.mesh, obj.T, 0)]).render(camera, supersample=2)
        a, b = splat.alpha > 0.5, mesh.alpha > 0.5
        assert (a & b).sum() / (a | b).sum() > 0.75, obj.name
        core = (splat.alpha > 0.95) & (mesh.alpha > 0.99)
        assert core.sum() > 200 and np.abs(splat.rgb[core] - mesh.albedo[core]).mean() < 0.05, obj.name


@pytest.mark.parametrize("axes", ["z-up", "y-down"])
def test_ply_axes_option(synth, exported, tmp_path, axes):
    _, result, inputs = synth
    files = export_scene(
        result, inputs, tmp_path, ExportConfig(object_gaussians_per_pixel=PER_PIXEL, ply_axes=axes, previews=False)
    )
    assert not any(name.startswith("preview/") for name in files)
    out, _ = exported
    y_up = read_ply(out / "scene.ply").means.astype(np.float64)
    other = read_ply(tmp_path / "scene.ply").means.astype(np.float64)
    world = y_up @ GLTF[:3, :3]  # the y-up file converted back to world axes
    np.testing.assert_allclose(other, points_to_axes(world, axes), atol=1e-5)
    doc = json.loads((tmp_path / "transforms.json").read_text())
    assert doc["axes"]["export"] == axes
    for entry, obj in zip(doc["objects"], result.objects):
        if entry["status"] == "placed":
            np.testing.assert_allclose(entry["T_export"], transform_to_axes(obj.T, axes), atol=1e-12)


# --- transforms.json -------------------------------------------------------------------


def test_transforms_json_validates_and_carries_both_frames(synth, exported):
    _, result, _ = synth
    out, _ = exported
    doc = json.loads((out / "transforms.json").read_text())
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    jsonschema.Draft202012Validator(SCHEMA).validate(doc)
    assert doc["version"] == 1 and doc["axes"]["export"] == "y-up"
    np.testing.assert_array_equal(doc["axes"]["world_to_export"], GLTF)
    assert doc["camera_height"] == pytest.approx(result.camera_height)
    assert len(doc["layout"]["polygon"]) == len(result.background.layout.polygon)
    assert [e["name"] for e in doc["objects"]] == [o.name for o in result.objects]
    for entry, obj in zip(doc["objects"], result.objects):
        assert entry["label"] == obj.label and entry["asset"] == obj.asset.source
        assert entry["seconds"] == {"generate": 0.1, "align": 0.2}
        assert [s["stage"] for s in entry["stages"]] == ["align"]
        if obj.status == "placed":
            np.testing.assert_allclose(entry["T_world"], obj.T, atol=1e-12)
            np.testing.assert_allclose(entry["T_export"], GLTF @ obj.T @ GLTF.T, atol=1e-12)
            assert entry["files"] == {"glb": f"objects/{obj.name}.glb", "ply": f"objects/{obj.name}.ply"}
            assert entry["mask_iou"] == pytest.approx(obj.mask_iou)
        else:
            assert entry["status"] == "failed" and entry["error"] == "refine: the optimiser diverged"
            assert entry["T_world"] is None and entry["T_export"] is None and entry["mask_iou"] is None


def test_schema_rejects_inconsistent_entries(exported):
    out, _ = exported
    doc = json.loads((out / "transforms.json").read_text())
    validator = jsonschema.Draft202012Validator(SCHEMA)
    failed = next(e for e in doc["objects"] if e["status"] == "failed")
    broken = json.loads(json.dumps(doc))
    broken["objects"][doc["objects"].index(failed)].pop("error")
    assert not validator.is_valid(broken)
    broken = json.loads(json.dumps(doc))
    broken["objects"][0]["T_world"] = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    assert not validator.is_valid(broken)


# --- mask IoU and previews -------------------------------------------------------------


def test_mask_iou_of_ground_truth_placements_is_high_and_drops_when_moved(synth, exported):
    scene, result, inputs = synth
    for obj in placed(result):
        assert obj.mask_iou > 0.9, obj.name
    assert result.objects[FAILED].mask_iou is None
    moved = [replace(o, T=o.T.copy()) for o in result.objects]
    moved[0].T[:3, 3] += [1.0, -1.0, 0.3]
    instances = SceneCaster.of(replace(result, objects=moved)).instance_map(inputs.panorama.height)
    assert mask_iou(inputs.instances[0].mask, instances == 0) < 0.5 * result.objects[0].mask_iou


def test_one_ray_cast_gives_the_instance_map_and_the_shaded_render(synth):
    _, result, inputs = synth
    caster = SceneCaster.of(result)
    height = inputs.panorama.height
    for h in (height, 2 * RENDER_HEIGHT):  # one cast; an instance map above the render's height
        instances, shaded = caster.views(h)
        assert np.array_equal(instances, caster.instance_map(h))
        assert shaded is not None and np.array_equal(shaded, caster.render(min(h, RENDER_HEIGHT)))
        assert (instances >= 0).any()
    assert caster.views(height, shaded=False)[1] is None


def test_previews_show_the_objects_colours_on_their_masks(synth, exported):
    _, result, inputs = synth
    out, files = exported
    assert {"preview/overlay.png", "preview/render_panorama.png", "preview/topdown.png"} <= set(files)
    overlay = np.asarray(Image.open(out / "preview" / "overlay.png").convert("RGB")).astype(int)
    pano = inputs.panorama.rgb.astype(int)
    assert overlay.shape == pano.shape
    colors = palette(len(result.objects))
    tinted = 0
    for k, (obj, inst) in enumerate(zip(result.objects, inputs.instances)):
        c = np.array(colors[k])
        exact = np.all(overlay == c, axis=2)
        assert exact[inst.mask].sum() > 0, obj.name  # outline drawn on the mask
        inside = inst.mask & ~exact  # small masks at this size are all outline
        if inside.any():
            assert np.abs(overlay[inside] - c).mean() < np.abs(pano[inside] - c).mean(), obj.name
            tinted += 1
    assert tinted >= 3
    render = np.asarray(Image.open(out / "preview" / "render_panorama.png"))
    assert render.shape == pano.shape and render.std() > 10
    top = np.asarray(Image.open(out / "preview" / "topdown.png").convert("RGB"))
    for k, obj in enumerate(result.objects):
        present = np.all(top == np.array(colors[k]), axis=2).any()
        assert present == (obj.status == "placed"), obj.name  # boxes of placed objects only


def test_file_stems_stay_inside_the_folder_and_unique():
    stems = file_stems(["chair_1", "../etc/passwd", "chair 1", "chair_1 ", ".hidden"])
    assert stems["chair_1"] == "chair_1"
    assert all("/" not in s and not s.startswith(".") for s in stems.values())
    assert len(set(stems.values())) == len(stems)


def test_scene_without_placed_objects_still_exports(synth, tmp_path):
    _, result, inputs = synth
    failed = [replace(o, status="failed", error="align: no depth") for o in result.objects]
    files = export_scene(
        replace(result, objects=failed, background=Background()), inputs, tmp_path, ExportConfig(previews=True)
    )
    assert "scene.ply" in files and not any(name.startswith("objects/") for name in files)
    assert validate(tmp_path / "scene.glb")["issues"]["numErrors"] == 0
    assert len(read_ply(tmp_path / "scene.ply")) == 0
    doc = json.loads((tmp_path / "transforms.json").read_text())
    jsonschema.Draft202012Validator(SCHEMA).validate(doc)
    assert doc["scene_ply"] == {"count": 0, "background": None, "objects": {}}
    assert doc["layout"] is None and all(e["status"] == "failed" for e in doc["objects"])


def test_transforms_json_says_what_each_object_stands_on_and_what_is_doubtful(synth, exported):
    """Ground-truth placements stand on the floor or on each other; an object whose
    support failed to place is left floating, and transforms.json says so."""
    scene, result, _ = synth
    out, _ = exported
    doc = json.loads((out / "transforms.json").read_text())
    jsonschema.Draft202012Validator(SCHEMA).validate(doc)
    entries = {o["name"]: o for o in doc["objects"] if o["status"] == "placed"}
    carried = {p.name for p in scene.objects if p.support == scene.objects[FAILED].name}
    for name, o in entries.items():
        if name in carried:
            assert o["support"] is None and any(w.startswith("floating") for w in o["warnings"]), o
        else:
            assert o["support"] in ("floor", "wall", "ceiling") or o["support"] in entries, o
            assert not any(w.startswith("floating") for w in o["warnings"]), o
    for p in scene.objects:
        if p.name in entries:  # the true asset: its own kind, no stand-in
            assert entries[p.name]["match"]["kind"] == p.label and not entries[p.name]["match"]["stand_in"]
    doubtful = [n for n, o in entries.items() if o["warnings"]]
    if doubtful:
        assert any(all(n in w for n in doubtful) for w in doc["warnings"]), doc["warnings"]


def test_the_novel_view_looks_at_the_objects_from_a_top_corner(synth):
    from pipeline.export.viewpoint import _box_corners, objects_camera
    from pipeline.geometry.boxes import oriented_box_of_mesh

    scene, result, _ = synth
    boxes = [oriented_box_of_mesh(o.asset.mesh, o.T) for o in placed(result)]
    layout = result.background.layout
    camera = objects_camera(layout, boxes, result.camera_height)
    position = camera.c2w[:3, 3]
    assert position[2] > 0.5  # up under the ceiling, above the panorama's eye height
    uv, z = camera.project(np.array([b.centre for b in boxes]))
    assert (z > 0).all()
    assert ((uv >= 0) & (uv <= [camera.width, camera.height])).all()  # every object in the picture
    uv, z = camera.project(np.concatenate([_box_corners(b) for b in boxes]))
    inside = (z > 0) & ((uv >= 0) & (uv <= [camera.width, camera.height])).all(axis=1)
    assert inside.mean() > 0.8  # and most of each
    from shapely.geometry import Point, Polygon

    assert Polygon(layout.polygon).contains(Point(position[:2]))
