import math

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.geometry import equirect as E

heights = st.sampled_from([4, 64, 256, 513, 2048])


@settings(max_examples=60, deadline=None)
@given(h=heights, fu=st.floats(0.0, 0.999999), fv=st.floats(0.0, 1.0))
def test_pixel_direction_pixel_identity(h, fu, fv):
    u, v = fu * 2 * h, fv * h
    d = E.pixel_to_direction(np.array(u), np.array(v), h)
    assert abs(np.linalg.norm(d) - 1.0) < 1e-12
    u2, v2 = E.direction_to_pixel(d, h)
    assert abs(v2 - v) < 1e-7 * h
    # longitude is defined up to the seam; away from the poles u must match exactly
    if 0.0 < fv < 1.0:
        du = (u2 - u + h) % (2 * h) - h
        assert abs(du) < 1e-6 * h


def test_axes_of_the_world_frame():
    assert np.allclose(E.lonlat_to_direction(0.0, 0.0), [0, 1, 0])
    assert np.allclose(E.lonlat_to_direction(math.pi / 2, 0.0), [1, 0, 0])
    assert np.allclose(E.lonlat_to_direction(0.0, math.pi / 2), [0, 0, 1])
    H = 512
    # centre column looks along +Y, a quarter width to the right along +X
    d = E.pixel_to_direction(np.array(H + 0.0), np.array(H / 2), H)
    assert np.allclose(d, [0, 1, 0])
    d = E.pixel_to_direction(np.array(1.5 * H), np.array(H / 2), H)
    assert np.allclose(d, [1, 0, 0])


def test_pixel_centre_formula_and_wrap():
    H = 8
    lon, lat = E.pixel_grid_lonlat(H)
    assert np.allclose(lon[0], 2 * math.pi * (0.5 / 16 - 0.5))
    assert np.allclose(lat[0], math.pi * (0.5 - 0.5 / 8))
    u, _ = E.lonlat_to_pixel(np.array(math.pi + 0.1), np.array(0.0), H)
    u2, _ = E.lonlat_to_pixel(np.array(-math.pi + 0.1), np.array(0.0), H)
    assert np.allclose(u, u2)
    assert np.allclose(E.wrap_lon(np.array([math.pi + 0.1, -math.pi - 0.1])), [-math.pi + 0.1, math.pi - 0.1])


def test_grid_directions_unit_and_match_scalar():
    H = 32
    g = E.pixel_grid_directions(H)
    assert g.shape == (H, 2 * H, 3)
    assert np.allclose(np.linalg.norm(g, axis=-1), 1.0)
    assert np.allclose(g[5, 7], E.pixel_to_direction(np.array(7.5), np.array(5.5), H))


def test_torch_matches_numpy_and_is_differentiable():
    rng = np.random.default_rng(0)
    H = 100
    u = rng.uniform(0, 2 * H, 1000)
    v = rng.uniform(1, H - 1, 1000)
    d_np = E.pixel_to_direction(u, v, H)
    ut = torch.tensor(u, requires_grad=True)
    d_t = E.pixel_to_direction_torch(ut, torch.tensor(v), H)
    assert np.allclose(d_t.detach().numpy(), d_np, atol=1e-12)
    d_t.sum().backward()
    assert torch.isfinite(ut.grad).all()
    u2, v2 = E.direction_to_pixel_torch(torch.tensor(d_np), H)
    assert np.allclose(u2.numpy(), u, atol=1e-8) and np.allclose(v2.numpy(), v, atol=1e-8)
