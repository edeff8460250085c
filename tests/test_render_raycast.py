import math

import numpy as np
import pytest
import trimesh
from PIL import Image
from render_helpers import checker_image, checker_quad, kenney_path, slab_hits
from scipy.ndimage import map_coordinates
from trimesh.visual.texture import TextureVisuals

from pipeline.assets.frame import rotation_to_local
from pipeline.geometry.camera import EquirectCamera, PinholeCamera
from pipeline.geometry.depth import backproject_equirect, backproject_pinhole
from pipeline.geometry.transforms import affine_from_rts, euler_zyx, yaw_matrix
from pipeline.render import (
    UNLIT,
    Light,
    RayCaster,
    build_mesh_scene,
    reference_cameras,
    render_mesh,
    render_mesh_views,
    render_reference_views,
)
from pipeline.render.materials import sample_texture
from pipeline.render.rays import ray_directions


def cube_pose(yaw_deg=30.0, t=(0.3, 3.0, -0.2)):
    T = np.eye(4)
    T[:3, :3] = yaw_matrix(math.radians(yaw_deg)) @ euler_zyx(0, 0.2, 0.1)
    T[:3, 3] = t
    return T


def check_against_slab(res, camera, T, half, instance_id):
    origin = camera.center
    d = ray_directions(camera)[0].reshape(-1, 3)
    t, n = slab_hits(origin, d, T, half)
    hit = np.isfinite(t)
    assert hit.any() and (~hit).any()
    assert np.array_equal(res.instance.reshape(-1) == instance_id, hit)
    assert np.array_equal(res.instance.reshape(-1)[~hit], np.full((~hit).sum(), -1))
    expected = t * (d @ camera.c2w[:3, 2]) if isinstance(camera, PinholeCamera) else t
    depth = res.depth.reshape(-1)
    assert np.all(np.isinf(depth[~hit]))
    assert np.abs(depth[hit] - expected[hit]).max() < 1e-4
    assert np.abs(res.normal.reshape(-1, 3)[hit] - n[hit]).max() < 1e-5
    assert np.all(res.normal.reshape(-1, 3)[~hit] == 0)
    assert np.array_equal(res.alpha.reshape(-1), hit.astype(np.float32))


def test_cube_pinhole_depth_ids_normals_exact():
    T = cube_pose()
    cam = PinholeCamera.look(5.0, -3.0, 60.0, 96, 64)
    res = render_mesh([(trimesh.creation.box([1, 1, 1]), T, 7)], cam)
    check_against_slab(res, cam, T, np.full(3, 0.5), 7)


@pytest.mark.parametrize("pano_yaw", [0.0, 40.0])
def test_cube_equirect_depth_ids_normals_exact(pano_yaw):
    # One cube in front, one straddling the seam behind the camera.
    c2w = np.eye(4)
    c2w[:3, :3] = yaw_matrix(math.radians(pano_yaw))
    c2w[:3, 3] = [0.1, -0.2, 0.05]
    cam = EquirectCamera(c2w, 64)
    for T, i in ((cube_pose(), 3), (cube_pose(10.0, (0.0, -2.5, 0.4)), 4)):
        res = render_mesh([(trimesh.creation.box([1, 1, 1]), T, i)], cam)
        check_against_slab(res, cam, T, np.full(3, 0.5), i)


def test_instances_occlude_in_depth_order_and_keep_their_ids():
    box = trimesh.creation.box([1, 1, 1])
    near, far = np.eye(4), np.eye(4)
    near[:3, 3] = [0.0, 2.0, 0.0]
    far[:3, 3] = [1.2, 4.0, 0.0]
    cam = PinholeCamera.look(0.0, 0.0, 60.0, 64, 64)
    res = render_mesh([(box, far, 2), (box, near, 1)], cam)
    assert res.instance[32, 32] == 1 and res.depth[32, 32] == pytest.approx(1.5, abs=1e-5)
    assert set(np.unique(res.instance)) == {-1, 1, 2}


def test_sphere_from_inside_gives_its_radius_everywhere():
    r = 2.5
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=r)
    res = render_mesh(sphere, EquirectCamera(np.eye(4), 64))
    # Faces are chords: the exact depth lies between the nearest face plane and r.
    tri = sphere.triangles
    plane = np.abs(np.einsum("ij,ij->i", sphere.face_normals, tri[:, 0])).min()
    assert plane > r * (1 - 1e-3)
    assert res.alpha.min() == 1.0
    assert res.depth.min() >= plane - 1e-5 and res.depth.max() <= r + 1e-5


def test_backprojected_depth_lands_on_the_room_walls():
    half = np.array([3.0, 2.5, 1.5])
    T = np.eye(4)
    T[:3, 3] = [0.4, -0.3, 0.2]
    room = [(trimesh.creation.box(2 * half), T, 0)]
    pano = render_mesh(room, EquirectCamera(np.eye(4), 48))
    pts = backproject_equirect(pano.depth).reshape(-1, 3)
    assert np.abs(np.abs((pts - T[:3, 3]) / half).max(axis=1) - 1.0).max() * half.min() < 1e-3
    cam = PinholeCamera.look(30.0, 20.0, 70.0, 64, 48)
    crop = render_mesh(room, cam)
    pts = backproject_pinhole(crop.depth, cam).reshape(-1, 3)
    assert np.abs(np.abs((pts - T[:3, 3]) / half).max(axis=1) - 1.0).max() * half.min() < 1e-3


def _point_on_mesh(points: np.ndarray, mesh: trimesh.Trimesh, tol: float) -> np.ndarray:
    """For each point: is it within tol of a face plane with its projection inside that face?"""
    keep = mesh.area_faces > 1e-12  # degenerate faces have no plane
    tri = mesh.triangles[keep]
    n = mesh.face_normals[keep]
    ok = np.zeros(len(points), bool)
    for chunk in np.array_split(np.arange(len(points)), max(1, len(points) // 500)):
        p = points[chunk][:, None, :]
        dist = np.einsum("pfc,fc->pf", p - tri[None, :, 0], n)
        q = p - dist[..., None] * n[None]
        e0, e1 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        w = q - tri[None, :, 0]
        d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
        d20, d21 = (w * e0).sum(-1), (w * e1).sum(-1)
        den = d00 * d11 - d01 * d01
        b1 = (d11 * d20 - d01 * d21) / den
        b2 = (d00 * d21 - d01 * d20) / den
        inside = (b1 >= -1e-6) & (b2 >= -1e-6) & (b1 + b2 <= 1 + 1e-6)
        ok[chunk] = np.any(inside & (np.abs(dist) < tol), axis=1)
    return ok


def local_transform(scene: trimesh.Scene) -> np.ndarray:
    """4x4 taking a glTF (+Y up) scene into the asset local frame."""
    lo, hi = scene.bounds
    R = rotation_to_local("+y")
    ext = np.abs(R) @ (hi - lo)
    T = np.eye(4)
    T[:3, :3] = R / ext.max()
    T[:3, 3] = -R @ ((lo + hi) / 2) / ext.max()
    return T


def test_backprojected_depth_lands_on_a_kenney_model():
    scene = trimesh.load(kenney_path("chair"), force="scene")
    T = local_transform(scene)
    mesh = scene.to_geometry()
    mesh.apply_transform(T)
    for cam in reference_cameras(80)[:2]:
        res = render_mesh([(scene, T, 0)], cam)
        assert res.mask.sum() > 200
        pts = backproject_pinhole(res.depth, cam)[res.mask]
        assert _point_on_mesh(pts, mesh, 1e-3).all()


def test_checker_quad_shows_the_texture_at_the_hit_uvs():
    image = checker_image(squares=8, texels=8)
    quad = checker_quad(image)
    cam = PinholeCamera.look(0.0, 0.0, 40.0, 128, 128, position=(0.0, -2.0, 0.0))
    res = render_mesh(quad, cam, light=UNLIT)
    d = ray_directions(cam)[0]
    t = 2.0 / d[..., 1]
    x = cam.center[0] + t * d[..., 0]
    z = cam.center[2] + t * d[..., 2]
    u, v = x + 0.5, z + 0.5
    inside = (u > 0) & (u < 1) & (v > 0) & (v < 1)
    assert np.array_equal(res.mask, inside)
    # Away from square borders (1 texel), bilinear sampling gives the square's colour.
    col, row = u * 8, (1 - v) * 8
    clear = inside & (np.abs(col - np.round(col)) > 1 / 8) & (np.abs(row - np.round(row)) > 1 / 8)
    expected = image[(row[clear] * 8).astype(int), (col[clear] * 8).astype(int)] / 255.0
    assert clear.sum() > 5000
    assert np.abs(res.albedo[clear] - expected).max() < 1e-5
    assert np.abs(res.rgb[clear] - expected).max() < 1e-5  # unlit
    # Everywhere: the rendered colour is the bilinear texture sample at the hit's UV.
    rows, cols = (1 - v[inside]) * 64 - 0.5, u[inside] * 64 - 0.5
    ref = (
        np.stack(
            [
                map_coordinates(image[..., c].astype(np.float64), [rows, cols], order=1, mode="grid-wrap")
                for c in range(3)
            ],
            axis=-1,
        )
        / 255.0
    )
    assert np.abs(res.albedo[inside] - ref).max() < 2e-3


def test_simple_material_textures_render_like_pbr():
    image = checker_image(squares=4, texels=4)
    pbr = checker_quad(image)
    simple = pbr.copy()
    simple.visual = TextureVisuals(uv=pbr.visual.uv, image=Image.fromarray(image))
    cam = PinholeCamera.look(0.0, 0.0, 40.0, 48, 48, position=(0.0, -2.0, 0.0))
    a, b = render_mesh(pbr, cam, light=UNLIT), render_mesh(simple, cam, light=UNLIT)
    assert np.abs(a.albedo - b.albedo).max() < 1e-6


def test_texture_sampling_is_bilinear_and_repeats():
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, (7, 11, 4), dtype=np.uint8)
    uv = rng.uniform(-2, 3, (500, 2))
    out = sample_texture(tex, uv)
    ref = (
        np.stack(
            [
                map_coordinates(
                    tex[..., c].astype(np.float64),
                    [(1 - uv[:, 1]) * 7 - 0.5, uv[:, 0] * 11 - 0.5],
                    order=1,
                    mode="grid-wrap",
                )
                for c in range(4)
            ],
            axis=-1,
        )
        / 255.0
    )
    assert np.abs(out - ref).max() < 1e-5


def test_vertex_and_face_colours():
    tri = trimesh.Trimesh([[-1, 0, -1], [1, 0, -1], [0, 0, 1]], [[0, 2, 1]], process=False)
    tri.visual.vertex_colors = [[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255]]
    cam = PinholeCamera.look(0.0, 0.0, 60.0, 48, 48, position=(0.0, -2.0, 0.0))
    res = render_mesh(tri, cam, light=UNLIT)
    d = ray_directions(cam)[0][res.mask]
    p = cam.center + d * (2.0 / d[:, 1:2])
    # barycentric weights of (x, z) in the triangle
    A = np.array([[-1, 1, 0], [-1, -1, 1], [1, 1, 1.0]])
    w = np.linalg.solve(A, np.stack([p[:, 0], p[:, 2], np.ones(len(p))]))
    assert np.abs(res.albedo[res.mask] - w.T).max() < 1e-4

    box = trimesh.creation.box([1, 1, 1])
    box.visual.face_colors = np.random.default_rng(0).integers(0, 256, (12, 4), dtype=np.uint8)
    front = np.flatnonzero(box.face_normals[:, 1] < -0.99)
    res = render_mesh(box, PinholeCamera.look(0, 0, 40, 32, 32, position=(0.0, -3.0, 0.0)), light=UNLIT)
    seen = {tuple(c) for c in np.round(res.albedo[res.mask] * 255).astype(int)}
    assert seen == {tuple(int(x) for x in box.visual.face_colors[f, :3]) for f in front}


@pytest.mark.parametrize("name, colours", [("chair", 1), ("chairModernCushion", 2)])
def test_kenney_glb_renders_with_its_material_colours(name, colours):
    scene = trimesh.load(kenney_path(name), force="scene")
    factors = np.array([np.asarray(g.visual.material.baseColorFactor[:3]) / 255.0 for g in scene.geometry.values()])
    T = local_transform(scene)
    cams = reference_cameras(96)
    caster = RayCaster([(scene, T, 0)])
    seen = []
    for res in caster.render_views(cams, light=UNLIT):
        albedo = res.albedo[res.mask]
        assert res.mask.mean() > 0.02
        assert np.abs(albedo[:, None, :] - factors[None]).max(axis=2).min(axis=1).max() < 1e-6
        assert 0.05 < albedo.mean() < 0.95
        seen.append(albedo)
    assert len(np.unique(np.concatenate(seen).round(6), axis=0)) == colours
    front = caster.render(cams[0])
    shaded = front.rgb[front.mask]
    assert 0.1 < shaded.min() < shaded.max() < 1.0
    # The asset library's vertex-coloured, normalised copy renders identically.
    from render_helpers import kenney_local

    lib = RayCaster(kenney_local(name))
    for a, b in zip(caster.render_views(cams, light=UNLIT), lib.render_views(cams, light=UNLIT)):
        assert (a.instance != b.instance).mean() < 0.002
        both = a.mask & b.mask
        assert np.abs(a.albedo[both] - b.albedo[both]).max() < 2.0 / 255
        assert np.abs(a.depth[both] - b.depth[both]).max() < 1e-4


def test_headlight_and_directional_shading():
    quad = trimesh.Trimesh([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]], [[0, 2, 1], [0, 3, 2]], process=False)
    quad.visual.face_colors = [200, 100, 50, 255]
    cam = PinholeCamera.look(0.0, 0.0, 30.0, 16, 16, position=(0.0, -3.0, 0.0))
    albedo = np.array([200, 100, 50]) / 255.0
    res = render_mesh(quad, cam)
    d = ray_directions(cam)[0]
    cos = d[..., 1]  # headlight: n = -Y faces the camera, light comes from -d
    assert np.abs(res.rgb - albedo * (0.35 + 0.65 * cos)[..., None]).max() < 1e-5
    light = Light(direction=(0.0, -1.0, 1.0), ambient=0.2, diffuse=0.8)
    res = render_mesh(quad, cam, light=light)
    assert np.abs(res.rgb - albedo * (0.2 + 0.8 / math.sqrt(2))).max() < 1e-5
    assert np.allclose(res.normal[res.mask], [0, -1, 0])


def test_supersampling_gives_fractional_coverage_and_keeps_centre_buffers():
    # A quad whose left edge passes through the centres of pixel column 8.
    cam = PinholeCamera.look(0.0, 0.0, 60.0, 16, 16, position=(0.0, -2.0, 0.0))
    x_edge = (8.5 - cam.K[0, 2]) / cam.K[0, 0] * 2.0
    quad = trimesh.Trimesh(
        [[x_edge, 0, -5], [9, 0, -5], [9, 0, 5], [x_edge, 0, 5]], [[0, 2, 1], [0, 3, 2]], process=False
    )
    plain = render_mesh(quad, cam)
    ss = render_mesh(quad, cam, supersample=4)
    assert np.allclose(ss.alpha[:, 8], 0.5) and np.all(ss.alpha[:, 9:] == 1) and np.all(ss.alpha[:, :8] == 0)
    assert np.array_equal(ss.instance, plain.instance) and np.array_equal(ss.depth, plain.depth)
    assert np.allclose(ss.rgb[:, 8], 0.5 * plain.rgb[:, 9], atol=0.02)


def test_views_batch_equals_single_renders_and_scene_reuse():
    box = trimesh.creation.box([1, 1, 1])
    scene = build_mesh_scene([(box, cube_pose(), 1)])
    cams = [PinholeCamera.look(0.0, 0.0, 50.0, 40, 30), EquirectCamera(np.eye(4), 20)]
    batch = render_mesh_views(scene, cams)
    for cam, b in zip(cams, batch):
        single = render_mesh(scene, cam)
        for field in ("rgb", "albedo", "depth", "instance", "normal", "alpha"):
            assert np.array_equal(getattr(b, field), getattr(single, field))


def test_empty_scene_and_bad_inputs():
    res = render_mesh([], PinholeCamera.look(0, 0, 60, 8, 8))
    assert np.all(res.instance == -1) and np.all(np.isinf(res.depth)) and np.all(res.alpha == 0)
    box = trimesh.creation.box()
    with pytest.raises(ValueError, match="instance ids must be >= 0"):
        render_mesh([(box, np.eye(4), -1)], PinholeCamera.look(0, 0, 60, 8, 8))
    with pytest.raises(ValueError, match="4x4"):
        render_mesh([(box, np.eye(3), 0)], PinholeCamera.look(0, 0, 60, 8, 8))
    with pytest.raises(TypeError, match="tuple"):
        render_mesh([box], PinholeCamera.look(0, 0, 60, 8, 8))
    with pytest.raises(ValueError, match="supersampling factor"):
        render_mesh(box, PinholeCamera.look(0, 0, 60, 8, 8), supersample=0)


def test_reference_cameras_follow_the_conventions():
    cams = reference_cameras()
    assert [c.width for c in cams] == [518] * 4
    for a, cam in zip((0, 90, 180, 270), cams):
        lon, lat = math.radians(a), math.radians(-20)
        d = np.array([math.cos(lat) * math.sin(lon), math.cos(lat) * math.cos(lon), math.sin(lat)])
        assert np.allclose(cam.center, -2.6 * d)
        assert np.allclose(cam.c2w[:3, 2], d) and abs(cam.c2w[2, 0]) < 1e-12  # no roll
        assert cam.fov_deg == pytest.approx(40.0)
        uv, z = cam.project(np.zeros((1, 3)))
        assert np.allclose(uv, [[259.0, 259.0]]) and z[0] == pytest.approx(2.6)
    # Any asset inside [-0.5, 0.5]^3 stays inside every view.
    box = trimesh.creation.box([1, 1, 1])
    T = affine_from_rts(euler_zyx(0.3, 0.5, 0.2), np.zeros(3), np.ones(3))
    box.apply_transform(T)
    box.apply_scale(1.0 / box.extents.max())
    views = render_reference_views(box, 64, supersample=2)
    assert views.images.shape == (4, 64, 64, 3) and views.masks.shape == (4, 64, 64)
    for mask in views.masks:
        assert mask.sum() > 100 and mask[0].max() == mask[-1].max() == mask[:, 0].max() == mask[:, -1].max() == 0
    front = views.images[0][views.masks[0] > 0]
    assert front.mean() > 0.1
