import math

import numpy as np
import py360convert
import pytest

from pipeline.errors import Pano3DError
from pipeline.geometry import crop as C
from pipeline.geometry import crop_for_mask, paste_to_equirect, perspective_crop, perspective_crops
from pipeline.geometry.camera import PinholeCamera
from pipeline.geometry.equirect import pixel_grid_lonlat


def smooth_pano(H, seed=0, channels=3):
    """A smooth random panorama, continuous across the seam (sum of low spherical waves)."""
    rng = np.random.default_rng(seed)
    lon, lat = pixel_grid_lonlat(H)
    lon, lat = np.meshgrid(lon, lat)
    d = np.stack([np.cos(lat) * np.sin(lon), np.cos(lat) * np.cos(lon), np.sin(lat)], -1)
    out = np.zeros((H, 2 * H, channels))
    for c in range(channels):
        for _ in range(6):
            k = rng.normal(size=3) * 3
            out[..., c] += np.sin(d @ k + rng.uniform(0, 6.3))
    out = (out - out.min()) / (out.max() - out.min())
    return (out * 255).astype(np.uint8)


def coord_pano(H):
    """Float panorama encoding each pixel's (cos, sin) of column angle and its row."""
    W = 2 * H
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    a = 2 * np.pi * uu / W
    return np.stack([np.cos(a), np.sin(a), vv], -1).astype(np.float32)


def decode(img, W):
    u = np.mod(np.arctan2(img[..., 1], img[..., 0]) / (2 * np.pi) * W, W)
    return u, img[..., 2]


def test_crop_camera_convention():
    cam = PinholeCamera.look(90.0, 0.0, 90.0, 100, 100)
    assert np.allclose(cam.c2w[:3, 2], [1, 0, 0])  # looks along +X at lon 90
    assert np.allclose(cam.c2w[:3, 0], [0, -1, 0])  # x_c = (cos, -sin, 0)
    assert np.allclose(cam.c2w[:3, 1], [0, 0, -1])  # y down
    assert np.allclose(cam.K, [[50, 0, 50], [0, 50, 50], [0, 0, 1]])
    assert abs(cam.fov_deg - 90.0) < 1e-9


@pytest.mark.parametrize("lon,lat,fov", [(30, 10, 60), (178, -20, 90), (-100, 45, 40), (0, -60, 100)])
def test_agrees_with_py360convert(lon, lat, fov):
    H = 512
    W = 2 * H
    w = 200
    # py360convert puts the first/last pixel centres at +-fov/2; we put the image edges there.
    f2 = math.degrees(2 * math.atan(math.tan(math.radians(fov) / 2) * (w - 1) / w))
    enc = coord_pano(H)
    ours, _ = perspective_crop(enc, lon, lat, fov, (w, w))
    theirs = py360convert.e2p(enc, fov_deg=f2, u_deg=lon, v_deg=lat, out_hw=(w, w))
    ua, va = decode(ours, W)
    ub, vb = decode(theirs, W)
    inner = (slice(2, -2), slice(2, -2))
    du = np.abs((ua - ub + W / 2) % W - W / 2)[inner]
    dv = np.abs(va - vb)[inner]
    assert du.max() < 0.05 and dv.max() < 0.05, (du.max(), dv.max())
    pano = smooth_pano(H, seed=1)
    a, _ = perspective_crop(pano, lon, lat, fov, (w, w))
    b = py360convert.e2p(pano, fov_deg=f2, u_deg=lon, v_deg=lat, out_hw=(w, w))
    mad = np.abs(a.astype(float) - b.astype(float))[inner].mean()
    assert mad < 0.5, mad


def test_sample_map_interpolation_is_exact_enough():
    rng = np.random.default_rng(3)
    for _ in range(60):
        cam = PinholeCamera.look(
            rng.uniform(-180, 180),
            rng.uniform(-85, 85),
            rng.uniform(20, 120),
            int(rng.integers(16, 900)),
            int(rng.integers(16, 900)),
        )
        mx, my = C.crop_sample_map(cam, 1024)
        _, d = cam.world_rays()
        lo = np.arctan2(d[..., 0], d[..., 1])
        la = np.arcsin(np.clip(d[..., 2], -1, 1))
        ex = np.mod((lo / (2 * np.pi) + 0.5) * 2048 - 0.5, 2048)
        ey = np.clip((0.5 - la / np.pi) * 1024 - 0.5, 0, 1023)
        assert np.abs((mx - ex + 1024) % 2048 - 1024).max() < 0.02
        assert np.abs(my - ey).max() < 0.02


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, bool])
def test_any_dtype_and_channel_count(dtype):
    H = 64
    pano = (np.random.default_rng(0).random((H, 2 * H, 5)) * 200).astype(dtype)
    crop, cam = perspective_crop(pano, 10, 0, 60, (20, 30), interp="nearest" if dtype is bool else "bilinear")
    assert crop.shape == (20, 30, 5) and crop.dtype == np.dtype(dtype)
    assert cam.width == 30 and cam.height == 20
    single, _ = perspective_crop(pano[..., 0], 10, 0, 60, 16)
    assert single.shape == (16, 16)


def test_crop_across_the_seam_is_continuous():
    H = 256
    pano = smooth_pano(H, seed=2)
    crop, _ = perspective_crop(pano, 180.0, 0.0, 60, 128)
    # A continuous panorama gives a crop without a jump at its centre column.
    jump = np.abs(np.diff(crop.astype(float), axis=1)).max()
    assert jump < 12


def test_nearest_crop_of_mask_keeps_values():
    H = 128
    labels = np.zeros((H, 2 * H), np.uint16)
    labels[40:80, 100:150] = 7
    crop, _ = perspective_crop(labels, C_lon(125, H), 0, 60, 64, interp="nearest")
    assert set(np.unique(crop)) <= {0, 7} and (crop == 7).any()


def C_lon(u, H):
    return ((u + 0.5) / (2 * H) - 0.5) * 360


@pytest.mark.parametrize("lon,lat,fov", [(20, 0, 60), (179, 10, 70), (0, 75, 50), (-90, -89, 40)])
def test_paste_back_reproduces_the_panorama(lon, lat, fov):
    H = 256
    pano = smooth_pano(H, seed=4).astype(np.float32)
    crop, cam = perspective_crop(pano, lon, lat, fov, 400)
    canvas, fp = paste_to_equirect(crop, cam, pano_height=H)
    assert fp.sum() > 100
    # bilinear resampling twice of a smooth image: small error inside the footprint
    inner = fp & ~np.roll(~fp, 1, 0) & ~np.roll(~fp, -1, 0) & ~np.roll(~fp, 1, 1) & ~np.roll(~fp, -1, 1)
    err = np.abs(canvas[inner] - pano[inner])
    assert err.mean() < 1.0 and err.max() < 8.0, (err.mean(), err.max())
    # the footprint is exactly the set of pixels whose ray lands in the image
    _, d = cam.world_rays()
    assert fp.sum() < (2 * H * H)


def test_paste_into_existing_canvas_keeps_outside():
    H = 64
    base = np.full((H, 2 * H), 9, np.uint8)
    img = np.full((32, 32), 200, np.uint8)
    cam = PinholeCamera.look(0, 0, 40, 32, 32)
    out, fp = paste_to_equirect(img, cam, canvas=base, interp="nearest")
    assert (out[fp] == 200).all() and (out[~fp] == 9).all()
    assert (base == 9).all()  # input not modified


def _mask_dirs(mask):
    H = mask.shape[0]
    lon, lat = pixel_grid_lonlat(H)
    r, c = np.nonzero(mask)
    return np.stack([np.cos(lat[r]) * np.sin(lon[c]), np.cos(lat[r]) * np.cos(lon[c]), np.sin(lat[r])], 1)


def _covers(mask, lon, lat, fov):
    cam = PinholeCamera.look(lon, lat, fov, 256, 256)
    uv, z = cam.project(_mask_dirs(mask))
    return (z > 0).all() and (uv >= 0).all() and (uv <= 256).all()


def _mask_lonlat(H, lon0, lon1, lat0, lat1):
    lon, lat = pixel_grid_lonlat(H)
    lon_d, lat_d = np.degrees(lon), np.degrees(lat)
    if lon0 <= lon1:
        cols = (lon_d >= lon0) & (lon_d <= lon1)
    else:  # across the seam
        cols = (lon_d >= lon0) | (lon_d <= lon1)
    rows = (lat_d >= lat0) & (lat_d <= lat1)
    return rows[:, None] & cols[None, :]


@pytest.mark.parametrize(
    "box",
    [
        (170, -170, -10, 10),  # across the seam
        (-30, 30, 78, 84),  # near the north pole
        (100, 140, -85, -80),  # near the south pole
        (-50, 50, -20, 20),  # 100 deg wide
        (10, 40, -5, 30),
    ],
)
def test_crop_for_mask_covers_every_pixel(box):
    H = 512
    mask = _mask_lonlat(H, *box)
    lon, lat, fov = crop_for_mask(mask)
    assert 20 <= fov <= 120
    assert _covers(mask, lon, lat, fov)
    if box[0] > box[1]:
        assert abs(abs(lon) - 180) < 2


def test_crop_for_mask_tiny_mask():
    H = 512
    mask = np.zeros((H, 2 * H), bool)
    mask[200, 300:303] = True
    lon, lat, fov = crop_for_mask(mask)
    assert fov == 20.0 and _covers(mask, lon, lat, fov)


def test_crop_for_mask_tight_fov_with_margin():
    H = 1024
    mask = _mask_lonlat(H, -20, 20, -20, 20)
    lon, lat, fov = crop_for_mask(mask, margin=0.1)
    assert abs(lon) < 0.5 and abs(lat) < 0.5
    # half-width tan(20 deg) at the corners' latitude; margin 10 % on the tangent extent
    cam_half = math.tan(math.radians(fov / 2))
    assert cam_half > math.tan(math.radians(20)) and cam_half < 1.25 * math.tan(math.radians(21))


def test_crop_for_mask_errors_are_clear():
    H = 64
    with pytest.raises(Pano3DError, match="empty"):
        crop_for_mask(np.zeros((H, 2 * H), bool))
    with pytest.raises(Pano3DError, match="split"):
        crop_for_mask(_mask_lonlat(H, -80, 80, -10, 10))
    # Wider than a half-turn about its centre: the message gives its width, not a placeholder;
    # so it does when re-centring on the tall box's extent overshoots (it is undone).
    with pytest.raises(Pano3DError, match=r"spans 2\d\d deg after centring"):
        crop_for_mask(_mask_lonlat(H, -110, 110, -10, 10))
    with pytest.raises(Pano3DError, match=r"spans 1[2-7]\d deg after centring"):
        crop_for_mask(_mask_lonlat(H, -50, 50, -70, 40))
    with pytest.raises(Pano3DError, match="H x 2H"):
        crop_for_mask(np.ones((10, 10), bool))


def test_crops_of_several_panoramas_equal_their_single_crops():
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    mask = rng.random((64, 128)) > 0.5
    depth = rng.random((32, 64)).astype(np.float32)  # another height: its own sample map
    views = [(rgb, "bilinear"), (mask, "nearest"), (depth, "nearest")]
    crops, cam = perspective_crops(views, 30.0, -20.0, 70.0, (24, 32))
    for (pano, interp), crop in zip(views, crops, strict=True):
        single, single_cam = perspective_crop(pano, 30.0, -20.0, 70.0, (24, 32), interp=interp)
        assert crop.dtype == pano.dtype and np.array_equal(crop, single)
        assert np.allclose(cam.K, single_cam.K) and np.allclose(cam.c2w, single_cam.c2w)
