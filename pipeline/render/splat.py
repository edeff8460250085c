"""Tile-based Gaussian rasterizer (torch, on any device): 3D Gaussians (conventions section 5)
into a pinhole camera, and into an equirectangular one through six cube faces.

Pinhole, following the 3DGS reference rasterizer's image model:
- project each mean; its 2D covariance is J W Sigma W^T J^T (EWA: J the Jacobian of
  the perspective map at the mean, its x/z and y/z clamped to 1.3x the half field of
  view as 3DGS does) plus `blur` px^2 on the diagonal (3DGS's 0.3 low-pass);
- colour: the SH (degree 0-3) evaluated along the unit direction camera centre ->
  mean, + 0.5, clamped at 0; opacity sigmoid(logit);
- per pixel: alpha_i = min(0.99, o_i exp(-d^T Sigma_2D^-1 d / 2)), skipped below
  1/255, composited front to back in order of the means' camera z:
  C = sum_i c_i alpha_i prod_{j<i} (1 - alpha_j) + T_final * background;
- a Gaussian's footprint is the axis-aligned box where its alpha can reach 1/255,
  i.e. +- sqrt(2 ln(255 o) Sigma_xx) in x (tight, opacity aware);
- pixel centres are at (i + 0.5, j + 0.5) in the convention's pixel coordinates
  (u = fx x / z + cx), exactly where the mesh ray caster casts its rays.

Tiles of `tile` x `tile` pixels each get the depth-sorted list of the Gaussians whose
footprint touches them (one global sort of (tile, depth) keys). Tiles are composited
in rounds of `_CHUNK` Gaussians, in batches sized so one round's temporaries stay
under `_BUDGET` elements; a tile leaves once every pixel's transmittance is < 1e-4
(3DGS's early stop) or its list is exhausted. Memory is therefore bounded by the
per-pair lists (O(pairs)) and the fixed round budget, never by N x pixels.

Equirectangular output: six 90-degree cube faces (slightly widened so bilinear
resampling never reads past a face edge) of side ceil(W / pi) (the equator's
angular resolution), rendered as pinholes and resampled bilinearly per panorama pixel
from the face its direction falls in. Depth is converted to ray length per face pixel
before resampling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.geometry.camera import EquirectCamera, PinholeCamera, intrinsics_from_fov, look_rotation
from pipeline.geometry.gaussians import Gaussians, eval_sh
from pipeline.render.rays import ray_directions
from pipeline.render.result import Camera
from pipeline.render.torch_rotations import quat_matrix

BLUR = 0.3
NEAR = 0.01
TILE = 8
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4
_LOG_ALPHA_MIN = math.log(ALPHA_MIN)
# Transmittance floor: far below T_MIN, far above float32 denormals.
_T_FLOOR = 1e-20
_CHUNK = 32
_BUDGET = 1 << 22
# Cube faces (lon, lat) in degrees: front, right, back, left, up, down.
_FACES = ((0.0, 0.0), (90.0, 0.0), (180.0, 0.0), (-90.0, 0.0), (0.0, 90.0), (0.0, -90.0))
_FACE_PAD = 2


@dataclass(frozen=True)
class SplatRender:
    """A Gaussian render: rgb (H, W, 3) float32 composited over the background; alpha
    (H, W) float32 accumulated opacity; depth (H, W) float32 opacity-weighted mean depth
    (z-depth for pinhole, ray length for equirectangular, metres), inf where alpha <
    1e-3; camera."""

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    camera: Camera


@dataclass(frozen=True)
class _World:
    """Gaussians ready for any camera at one centre: means relative to that centre
    (N, 3), covariance factors M = R diag(s) (N, 3, 3) with Sigma = M M^T, log opacity
    (N,), colours seen from the centre (N, 3); all float32 tensors."""

    means: torch.Tensor
    factors: torch.Tensor
    log_opacity: torch.Tensor
    colors: torch.Tensor


def _prepare(g: Gaussians, centre: np.ndarray, device: torch.device | str) -> _World:
    rel = np.asarray(g.means, dtype=np.float64) - centre
    dist = np.linalg.norm(rel, axis=1, keepdims=True)
    dirs = rel / np.where(dist > 0, dist, 1.0)
    colors = np.maximum(eval_sh(g.sh_dc, g.sh_rest if g.sh_rest.shape[1] else None, dirs), 0.0)

    def t(a) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)

    R = quat_matrix(t(g.quats))
    factors = R * torch.exp(t(g.log_scales))[:, None, :]
    log_opacity = torch.nn.functional.logsigmoid(t(g.opacity_logits).reshape(-1))
    return _World(t(rel), factors, log_opacity, t(colors))


def render_gaussians(
    gaussians: Gaussians,
    camera: Camera,
    *,
    background=(0.0, 0.0, 0.0),
    blur: float = BLUR,
    antialiased: bool = False,
    tile: int = TILE,
    device: torch.device | str = "cpu",
) -> SplatRender:
    """Rasterize Gaussians (world frame) into a pinhole or equirectangular camera.

    antialiased: scale each opacity by sqrt(det Sigma_2D / det(Sigma_2D + blur I)) so
    the low-pass keeps a splat's integrated opacity instead of inflating sub-pixel
    splats (gsplat's "antialiased" mode). Off by default, as 3DGS-trained splats expect.
    device: where the rasterizer's tensors live (the images come back as numpy).
    """
    n = len(gaussians)
    for name in ("log_scales", "quats", "opacity_logits", "sh_dc"):
        if len(getattr(gaussians, name)) != n:
            raise ValueError(f"Gaussians.{name} has {len(getattr(gaussians, name))} rows for {n} means")
    background = np.asarray(background, dtype=np.float32).reshape(3)
    world = _prepare(gaussians, camera.center, device)
    if isinstance(camera, PinholeCamera):
        rgb, alpha, depth = _rasterize(
            world, camera.c2w[:3, :3], camera.K, camera.width, camera.height, blur, antialiased, tile
        )
    elif isinstance(camera, EquirectCamera):
        rgb, alpha, depth = _equirect(world, camera, blur, antialiased, tile)
    else:
        raise TypeError(f"unsupported camera {type(camera).__name__}; use PinholeCamera or EquirectCamera")
    rgb = rgb + (1.0 - alpha[..., None]) * background
    depth = np.where(alpha > 1e-3, depth / np.maximum(alpha, 1e-3), np.inf).astype(np.float32)
    return SplatRender(rgb.astype(np.float32), alpha.astype(np.float32), depth, camera)


def _rasterize(
    world: _World, R_c2w: np.ndarray, K: np.ndarray, W: int, H: int, blur: float, antialiased: bool, tile: int
):
    """One pinhole view -> premultiplied rgb (H, W, 3), alpha (H, W), alpha-weighted
    z-depth (H, W), as numpy float32; on the device of `world`."""
    f32, device = torch.float32, world.means.device
    Rt = torch.as_tensor(R_c2w.T, dtype=f32, device=device)
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    p = world.means @ Rt.T
    x, y, z = p.unbind(-1)
    keep = z > NEAR
    idx = torch.nonzero(keep).squeeze(1)
    x, y, z = x[idx], y[idx], z[idx]
    Mc = Rt @ world.factors[idx]  # (M, 3, 3) camera-frame factors
    lim_x = 1.3 * max(cx, W - cx) / fx
    lim_y = 1.3 * max(cy, H - cy) / fy
    tx = (x / z).clamp(-lim_x, lim_x)
    ty = (y / z).clamp(-lim_y, lim_y)
    J0 = (fx / z)[:, None] * (Mc[:, 0, :] - tx[:, None] * Mc[:, 2, :])
    J1 = (fy / z)[:, None] * (Mc[:, 1, :] - ty[:, None] * Mc[:, 2, :])
    a = (J0 * J0).sum(1)
    b = (J0 * J1).sum(1)
    c = (J1 * J1).sum(1)
    det_sharp = a * c - b * b
    a, c = a + blur, c + blur
    det = a * c - b * b
    u = fx * x / z + cx
    v = fy * y / z + cy
    log_o = world.log_opacity[idx]
    if antialiased:
        log_o = log_o + 0.5 * torch.log(det_sharp.clamp_min(1e-30) / det)
    reach = 2.0 * (log_o - _LOG_ALPHA_MIN)  # q at which alpha = 1/255
    rx = torch.sqrt(reach.clamp_min(0) * a)
    ry = torch.sqrt(reach.clamp_min(0) * c)
    px0 = torch.ceil(u - rx - 0.5)
    px1 = torch.floor(u + rx - 0.5)
    py0 = torch.ceil(v - ry - 0.5)
    py1 = torch.floor(v + ry - 0.5)
    ok = (det > 0) & (reach > 0) & (px1 >= 0) & (px0 <= W - 1) & (py1 >= 0) & (py0 <= H - 1)
    ok &= torch.isfinite(u) & torch.isfinite(v)
    sel = torch.nonzero(ok).squeeze(1)
    ntx, nty = -(-W // tile), -(-H // tile)
    if sel.numel() == 0:
        return np.zeros((H, W, 3), np.float32), np.zeros((H, W), np.float32), np.zeros((H, W), np.float32)
    # One row per Gaussian, gathered once per round: u, v, conic (3), log opacity, rgb, z.
    # The extra last row is a sentinel with zero opacity for padding slots.
    params = torch.cat(
        [
            u[sel, None],
            v[sel, None],
            torch.stack([c[sel], -b[sel], a[sel]], 1) / det[sel, None],
            log_o[sel, None],
            world.colors[idx[sel]],
            z[sel, None],
        ],
        1,
    )
    params = torch.cat([params, params.new_zeros(1, params.shape[1])])
    params[-1, 5] = -math.inf
    tx0 = (px0[sel].clamp(0, W - 1) // tile).long()
    tx1 = (px1[sel].clamp(0, W - 1) // tile).long()
    ty0 = (py0[sel].clamp(0, H - 1) // tile).long()
    ty1 = (py1[sel].clamp(0, H - 1) // tile).long()

    # (tile, gaussian) pairs sorted by tile, then depth.
    nx = tx1 - tx0 + 1
    counts = nx * (ty1 - ty0 + 1)
    m = len(sel)
    gid = torch.repeat_interleave(torch.arange(m, device=device), counts)
    local = torch.arange(len(gid), device=device) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    tiles = (ty0[gid] + local // nx[gid]) * ntx + tx0[gid] + local % nx[gid]
    rank = torch.empty(m, dtype=torch.long, device=device)
    rank[torch.argsort(z[sel])] = torch.arange(m, device=device)
    key, order = torch.sort(tiles * m + rank[gid])
    sorted_gid = gid[order]
    per_tile = torch.bincount(tiles, minlength=ntx * nty)
    start = torch.cumsum(per_tile, 0) - per_tile

    P = tile * tile
    trans = torch.ones(ntx * nty, P, device=device)
    acc = torch.zeros(ntx * nty, P, 4, device=device)
    offs = torch.arange(tile, dtype=f32, device=device) + 0.5
    steps = torch.arange(_CHUNK, device=device)
    batch_tiles = max(1, _BUDGET // (_CHUNK * P))
    active = torch.nonzero(per_tile > 0).squeeze(1)
    last = len(sorted_gid) - 1
    r = 0
    while active.numel():
        for tb in torch.split(active, batch_tiles):
            k = r * _CHUNK + steps
            slot = (start[tb, None] + k[None, :]).clamp_max(last)
            g = torch.where(k[None, :] < per_tile[tb, None], sorted_gid[slot], m)  # (nb, L), m: sentinel
            q = params[g]  # (nb, L, 10)
            xs = (tb % ntx).to(f32)[:, None] * tile + offs  # (nb, T) pixel-centre columns
            ys = (tb // ntx).to(f32)[:, None] * tile + offs
            dx = xs[:, None, :] - q[..., 0, None]  # (nb, L, T)
            dy = ys[:, None, :] - q[..., 1, None]
            col_term = -0.5 * q[..., 2, None] * dx * dx
            row_term = -0.5 * q[..., 4, None] * dy * dy + q[..., 5, None]
            power = row_term[..., :, None] + col_term[..., None, :]  # (nb, L, T rows, T cols)
            power.addcmul_(dy[..., :, None], (q[..., 3, None] * dx)[..., None, :], value=-1.0)
            # Below 1/255 -> exactly 0 (3DGS's skip rule); also keeps exp() from producing
            # denormals, which are 10-20x slower on x86.
            power.masked_fill_(power < _LOG_ALPHA_MIN, -math.inf)
            alpha = power.exp_().clamp_max_(ALPHA_MAX).reshape(len(tb), _CHUNK, P)
            t_incl = torch.cumprod(1.0 - alpha, dim=1).clamp_min_(_T_FLOOR)
            weight = alpha  # reuse the buffer: w_l = T_{l-1} - T_l (transmittance within the round)
            weight[:, 0] = 1.0 - t_incl[:, 0]
            torch.sub(t_incl[:, :-1], t_incl[:, 1:], out=weight[:, 1:])
            contrib = torch.bmm(weight.transpose(1, 2), q[..., 6:])  # (nb, P, 4): rgb, z
            acc[tb] += trans[tb, :, None] * contrib
            trans[tb] = (trans[tb] * t_incl[:, -1]).clamp_min_(_T_FLOOR)
        r += 1
        active = active[(per_tile[active] > r * _CHUNK) & (trans[active].amax(1) > T_MIN)]

    def image(t: torch.Tensor) -> np.ndarray:
        C = t.shape[-1]
        full = t.reshape(nty, ntx, tile, tile, C).permute(0, 2, 1, 3, 4).reshape(nty * tile, ntx * tile, C)
        return full[:H, :W].cpu().numpy()

    out = image(acc)
    alpha_img = 1.0 - image(trans[..., None])[..., 0]
    return out[..., :3], alpha_img, out[..., 3]


def _bilinear(images: np.ndarray, face: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (F, h, w, C) images at array coordinates (x, y) of image `face`, edges clamped."""
    h, w = images.shape[1:3]
    x = np.clip(x, 0.0, w - 1.0)
    y = np.clip(y, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2)
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    top = images[face, y0, x0] * (1 - fx) + images[face, y0, x0 + 1] * fx
    bottom = images[face, y0 + 1, x0] * (1 - fx) + images[face, y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def _equirect(world: _World, camera: EquirectCamera, blur: float, antialiased: bool, tile: int):
    W = camera.width
    side = int(math.ceil(W / math.pi))
    size = side + 2 * _FACE_PAD
    fov = math.degrees(2.0 * math.atan(size / side))
    faces = []
    for lon, lat in _FACES:
        R = camera.c2w[:3, :3] @ look_rotation(math.radians(lon), math.radians(lat))
        faces.append(PinholeCamera(intrinsics_from_fov(fov, size, size), _pose(R, camera.center), size, size))
    layers = []
    for cam in faces:
        rgb, alpha, zdepth = _rasterize(world, cam.c2w[:3, :3], cam.K, size, size, blur, antialiased, tile)
        ray_length = zdepth * np.linalg.norm(cam.pixel_rays(np.float32), axis=-1)
        layers.append(np.concatenate([rgb, alpha[..., None], ray_length[..., None]], axis=-1))
    stack = np.stack(layers)
    d = ray_directions(camera)[0]  # (H, W, 3) world
    face = np.argmax(d @ np.stack([cam.c2w[:3, 2] for cam in faces]).T, axis=-1)  # largest forward component
    dc = np.empty_like(d)
    for f, cam in enumerate(faces):
        sel = face == f
        dc[sel] = d[sel] @ cam.c2w[:3, :3]  # into that face's camera frame
    K = faces[0].K
    x = K[0, 0] * dc[..., 0] / dc[..., 2] + K[0, 2] - 0.5
    y = K[1, 1] * dc[..., 1] / dc[..., 2] + K[1, 2] - 0.5
    out = _bilinear(stack, face, x, y)
    return out[..., :3], out[..., 3], out[..., 4]


def _pose(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    c2w = np.eye(4)
    c2w[:3, :3] = R
    c2w[:3, 3] = centre
    return c2w
