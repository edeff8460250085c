import numpy as np

from pipeline.geometry import (
    backproject_equirect,
    backproject_pinhole,
    perspective_crop,
    ray_length_to_zdepth,
    zdepth_to_ray_length,
)
from pipeline.geometry.camera import PinholeCamera


def test_equirect_sphere_backprojects_to_radius():
    H = 64
    pts = backproject_equirect(np.full((H, 2 * H), 2.5))
    assert np.allclose(np.linalg.norm(pts, axis=-1), 2.5)
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    assert np.allclose(backproject_equirect(np.full((H, 2 * H), 1.0), T).reshape(-1, 3).mean(0), [1, 2, 3], atol=0.05)


def test_unknown_depth_is_nan():
    d = np.ones((8, 16))
    d[0, 0] = 0
    d[1, 1] = np.inf
    pts = backproject_equirect(d)
    assert np.isnan(pts[0, 0]).all() and np.isnan(pts[1, 1]).all() and np.isfinite(pts[2, 2]).all()


def test_crop_depth_agrees_with_panorama_geometry():
    # a room-like panorama depth: a plane floor z = -1.5 seen from the origin
    H = 256
    from pipeline.geometry.equirect import pixel_grid_directions

    d = pixel_grid_directions(H)
    ray = np.where(d[..., 2] < -0.05, -1.5 / np.minimum(d[..., 2], -1e-9), 0.0).astype(np.float32)
    crop, cam = perspective_crop(ray, 40.0, -50.0, 60.0, 128)
    z = ray_length_to_zdepth(crop, cam)
    pts = backproject_pinhole(z, cam)
    ok = np.isfinite(pts[..., 2])
    assert ok.mean() > 0.9
    assert np.abs(pts[..., 2][ok] + 1.5).max() < 0.02
    assert np.allclose(zdepth_to_ray_length(z, cam), crop, rtol=1e-9)


def test_pinhole_backprojection_round_trip():
    cam = PinholeCamera.look(30, 10, 70, 40, 30, position=(1.0, -2.0, 0.5))
    rng = np.random.default_rng(0)
    z = rng.uniform(1, 5, (30, 40))
    pts = backproject_pinhole(z, cam).reshape(-1, 3)
    uv, zz = cam.project(pts)
    jj, ii = np.mgrid[0:30, 0:40]
    assert np.allclose(uv[:, 0], ii.ravel() + 0.5) and np.allclose(uv[:, 1], jj.ravel() + 0.5)
    assert np.allclose(zz, z.ravel())
