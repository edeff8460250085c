import math

import numpy as np
import pytest
import trimesh
from render_helpers import checker_image, checker_quad, kenney_local, psnr

from pipeline.geometry.camera import EquirectCamera, PinholeCamera
from pipeline.geometry.gaussians import Gaussians, eval_sh, rgb_to_sh_dc
from pipeline.render import UNLIT, reference_cameras, render_gaussians, render_mesh, surface_gaussians
from pipeline.render.splat import ALPHA_MAX, ALPHA_MIN, BLUR


def gaussians(means, scales, opacities, colours, sh_rest=None):
    n = len(means)
    return Gaussians(
        means=np.asarray(means, float),
        log_scales=np.log(np.asarray(scales, float)).reshape(n, 3),
        quats=np.tile([1.0, 0, 0, 0], (n, 1)),
        opacity_logits=np.log(np.asarray(opacities) / (1 - np.asarray(opacities))),
        sh_dc=rgb_to_sh_dc(np.asarray(colours, float)),
        sh_rest=np.zeros((n, 0, 3)) if sh_rest is None else sh_rest,
    )


@pytest.mark.parametrize("scale", [0.004, 0.03, 0.2])
def test_isotropic_gaussian_footprint_matches_the_analytic_2d_gaussian(scale):
    cam = PinholeCamera.look(0.0, 0.0, 60.0, 64, 48)
    z = 2.0
    g = gaussians([[0.0, z, 0.0]], [[scale] * 3], [0.7], [[1.0, 0.5, 0.2]])
    out = render_gaussians(g, cam)
    var = (cam.K[0, 0] * scale / z) ** 2 + BLUR
    j, i = np.mgrid[0:48, 0:64] + 0.5
    alpha = 0.7 * np.exp(-0.5 * ((i - 32) ** 2 + (j - 24) ** 2) / var)
    alpha = np.where(alpha >= ALPHA_MIN, np.minimum(alpha, ALPHA_MAX), 0.0)
    assert np.abs(out.alpha - alpha).max() < 1e-5
    assert np.abs(out.rgb - alpha[..., None] * [1.0, 0.5, 0.2]).max() < 1e-5
    assert np.allclose(out.depth[out.alpha > 1e-3], z, atol=1e-5)


def test_anisotropic_rotated_gaussian_uses_the_ewa_covariance():
    cam = PinholeCamera.look(0.0, 0.0, 60.0, 64, 64)
    q = np.array([math.cos(0.3), 0.0, math.sin(0.3), 0.0])  # about +Y = the optical axis
    g = Gaussians(
        means=np.array([[0.0, 2.0, 0.0]]),
        log_scales=np.log([[0.06, 0.02, 0.02]]),
        quats=q[None],
        opacity_logits=np.array([3.0]),
        sh_dc=np.zeros((1, 3)),
        sh_rest=np.zeros((1, 0, 3)),
    )
    out = render_gaussians(g, cam)
    f = cam.K[0, 0]
    # World x (scale 0.06) rotated by 0.6 rad about the view axis; image y is world -z.
    c, s = math.cos(0.6), math.sin(0.6)
    R2 = np.array([[c, -s], [s, c]])  # the long axis (cos, -sin) in world x-z is (cos, sin) in the image
    S = R2 @ np.diag([(f * 0.06 / 2) ** 2, (f * 0.02 / 2) ** 2]) @ R2.T + BLUR * np.eye(2)
    j, i = np.mgrid[0:64, 0:64] + 0.5
    d = np.stack([i - 32, j - 32], -1)
    q2 = np.einsum("...i,ij,...j->...", d, np.linalg.inv(S), d)
    o = 1 / (1 + math.exp(-3.0))
    alpha = o * np.exp(-0.5 * q2)
    alpha = np.where(alpha >= ALPHA_MIN, alpha, 0.0)
    assert np.abs(out.alpha - alpha).max() < 1e-4


def test_front_to_back_compositing_order():
    cam = PinholeCamera.look(0.0, 0.0, 60.0, 33, 33)  # odd size: the axis hits pixel (16, 16)'s centre
    red_near = ([0.0, 2.0, 0.0], [0.05] * 3, 0.8, [1.0, 0.0, 0.0])
    blue_far = ([0.0, 3.0, 0.0], [0.08] * 3, 0.9, [0.0, 0.0, 1.0])

    def render(*gs):
        g = gaussians([x[0] for x in gs], [x[1] for x in gs], [x[2] for x in gs], [x[3] for x in gs])
        return render_gaussians(g, cam, background=(0.0, 1.0, 0.0))

    a, b = render(red_near, blue_far), render(blue_far, red_near)
    assert np.array_equal(a.rgb, b.rgb)
    centre = a.rgb[16, 16]  # the pixel centre sits on both means: alpha = opacity
    assert np.allclose(centre, [0.8, 0.02 * 1.0, 0.2 * 0.9], atol=1e-5)
    assert a.alpha[16, 16] == pytest.approx(1 - 0.2 * 0.1, abs=1e-6)
    assert a.depth[16, 16] == pytest.approx((0.8 * 2 + 0.2 * 0.9 * 3) / 0.98, abs=1e-4)
    blue_near = ([0.0, 1.5, 0.0], *blue_far[1:])
    c = render(red_near, blue_near).rgb[16, 16]
    assert np.allclose(c, [0.1 * 0.8, 0.1 * 0.2, 0.9], atol=1e-5)


def test_view_dependent_colour_follows_the_sh():
    rng = np.random.default_rng(0)
    rest = rng.normal(scale=0.3, size=(1, 8, 3))
    mean = np.array([[0.4, 2.0, -0.3]])
    g = gaussians(mean, [[0.05] * 3], [0.99], [[0.5, 0.5, 0.5]], sh_rest=rest)
    cam = PinholeCamera.look(0.0, 0.0, 60.0, 64, 64)
    out = render_gaussians(g, cam)
    (u, v), _ = cam.project(mean)[0][0], None
    px, py = int(u), int(v)
    expected = np.maximum(eval_sh(g.sh_dc, rest, mean / np.linalg.norm(mean)), 0)[0]
    colour = out.rgb[py, px] / out.alpha[py, px]
    assert np.allclose(colour, expected, atol=1e-4)


# Splats made from a mesh are sub-pixel; 3DGS's 0.3 px^2 low-pass would inflate them
# into a blur (trained splats compensate for it), so they are rendered without it.


def test_dense_gaussians_rerender_a_textured_mesh():
    quad = checker_quad(checker_image(squares=6, texels=8))
    cam = PinholeCamera.look(8.0, -5.0, 40.0, 96, 96, position=(0.15, -1.9, 0.2))
    mesh = render_mesh(quad, cam, light=UNLIT, supersample=3)
    g = surface_gaussians(quad, 40_000)
    splats = render_gaussians(g, cam, blur=0.0)
    assert psnr(splats.rgb, mesh.rgb) >= 25.0
    assert np.abs(splats.alpha - mesh.alpha).mean() < 0.02
    assert psnr(render_gaussians(g, cam, antialiased=True).rgb, mesh.rgb) >= 25.0


def test_dense_gaussians_rerender_a_kenney_model():
    chair = kenney_local("chair")
    cam = reference_cameras(96)[0]
    mesh = render_mesh(chair, cam, light=UNLIT, supersample=3)
    splats = render_gaussians(surface_gaussians(chair, 40_000), cam, blur=0.0)
    assert psnr(splats.rgb, mesh.rgb) >= 25.0


def test_equirectangular_splats_match_the_mesh_panorama():
    half = np.array([3.0, 2.5, 1.4])
    room = trimesh.creation.box(2 * half)
    room.visual.face_colors = np.repeat(np.random.default_rng(2).integers(40, 255, (6, 4), dtype=np.uint8), 2, axis=0)
    T = np.eye(4)
    T[:3, 3] = [0.3, -0.2, 0.1]
    room.apply_transform(T)
    cam = EquirectCamera(np.eye(4), 48)
    mesh = render_mesh(room, cam, light=UNLIT, supersample=3)
    splats = render_gaussians(surface_gaussians(room, 40_000), cam, blur=0.0)
    assert splats.rgb.shape == (48, 96, 3)
    assert splats.alpha.mean() > 0.98  # sub-pixel splats without the low-pass: small dips
    rel = np.abs(splats.depth - mesh.depth) / mesh.depth
    assert np.median(rel) < 0.01
    assert psnr(splats.rgb, mesh.rgb) >= 25.0


def test_empty_and_invalid_input():
    cam = PinholeCamera.look(0.0, 0.0, 60.0, 16, 16)
    behind = gaussians([[0.0, -2.0, 0.0]], [[0.1] * 3], [0.9], [[1.0, 1.0, 1.0]])
    out = render_gaussians(behind, cam, background=(0.2, 0.3, 0.4))
    assert np.allclose(out.rgb, [0.2, 0.3, 0.4]) and np.all(out.alpha == 0) and np.all(np.isinf(out.depth))
    bad = Gaussians(
        means=np.zeros((2, 3)),
        log_scales=np.zeros((1, 3)),
        quats=np.zeros((2, 4)),
        opacity_logits=np.zeros(2),
        sh_dc=np.zeros((2, 3)),
        sh_rest=np.zeros((2, 0, 3)),
    )
    with pytest.raises(ValueError, match="log_scales has 1 rows for 2 means"):
        render_gaussians(bad, cam)
