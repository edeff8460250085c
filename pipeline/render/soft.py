"""Differentiable soft renderer (torch): surface samples of a mesh, moved by a
parameterised object transform T, projected into a pinhole camera and splatted with
small Gaussian kernels into a soft silhouette, a soft depth and a soft colour.
Gradients flow to every pose parameter (rotation, translation, log scale) and to the
samples themselves. Batched: B pose hypotheses render in one call.

Kernel size rule. Each sample stands for a surface patch of area a (total area / N;
samples are area-uniform and evenly spread, see `surface`). Under T = [R | t] diag(s) the patch's area becomes
a' = a |n * (s2 s3, s1 s3, s1 s2)| (n its local unit normal), and seen head-on at
depth z it covers a_px = a' f^2 / z^2 pixels. Its kernel is an isotropic Gaussian of
standard deviation

    sigma = clamp(KERNEL_SCALE * sqrt(a_px), SIGMA_MIN_PX, SIGMA_MAX_PX)

truncated at CUT sigma (shifted so it falls continuously to zero there: no jumps when
samples cross pixels). KERNEL_SCALE = 0.7 was chosen on the Kenney models (0.5 and 1.0
lose 0.5-1 point of mean IoU: noise holes below, edge blur above). Kernels scale with
the sample spacing, so the image is hole-free at any distance or sample count, and the
blur stays at about one sample spacing.

Silhouette. Each kernel carries the patch's projected area a_px |cos| (cos: between
the transformed normal and the viewing ray), normalised by the kernel's integral, so
their sum L(p) estimates how many surface layers cover pixel p (2 inside a closed
object, 1 on a single sheet, independent of pose, distance and sample count).
silhouette = 1 - exp(-BETA * L^2) with BETA = ln 2: 0.5 on the outline of a closed
object (where L drops to 1), 0.94 inside it, 0.5 on a single open sheet.

Depth and colour. A soft z-buffer: sample k weighs w_k exp(-(z_k - z_min) / tau) at a
pixel, tau = DEPTH_SOFTNESS x the hypothesis' depth range, so the front layer
dominates; depth and colour are the weighted means (0 / background where no kernel
reaches). A nearer surface also wins up to ~2 sigma into a farther neighbour, so
narrow grazing faces next to a crease take the nearer face's depth. Colour is the
samples' albedo shaded like the ray caster (`lighting`, headlight by default), or
plain albedo with light=None.

Accuracy (bench/render_bench.py, docs/benchmarks.md): the 0.5-level of the silhouette
against the ray-cast mask, 4 reference views at 128 x 128, over the 140 Kenney models:
IoU per model mean 0.96, min 0.86 with 4096 samples (97 % of the models >= 0.9); mean
0.98, min 0.93 with 16384 samples. The misses are structures one or two pixels thin
(stair treads, door frames seen edge-on), which the ~1 sample-spacing blur widens.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.geometry.camera import PinholeCamera
from pipeline.geometry.transforms import decompose_affine
from pipeline.render.lighting import HEADLIGHT, Light
from pipeline.render.meshscene import Geometry, Instance, MeshScene
from pipeline.render.surface import surface_points
from pipeline.render.torch_rotations import rotvec_matrix, yaw_matrix

KERNEL_SCALE = 0.7
SIGMA_MIN_PX = 0.5
SIGMA_MAX_PX = 8.0
CUT = 2.5
BETA = math.log(2.0)
DEPTH_SOFTNESS = 0.02
NEAR = 1e-3

_TAIL = math.exp(-0.5 * CUT * CUT)
# Integral of the truncated, shifted kernel over the plane, in units of 2 pi sigma^2.
_MASS = 1.0 - _TAIL * (1.0 + 0.5 * CUT * CUT)
#: Upper bounds of the splat-window buckets, in taps per side (odd: 2 CUT sigma + 1).
#: Fine steps where most samples are (5-9 taps at the aligners' 48-64 px views), coarse
#: above; each bucket is one gather and one index_add.
_WINDOWS = (3, 5, 7, 9, 11, 15, 21, 29)


@dataclass(frozen=True)
class SurfaceSamples:
    """N surface samples in the asset's frame: points (N, 3), unit normals (N, 3),
    albedo colours (N, 3) in [0, 1], areas (N,) of the surface patch each stands for."""

    points: torch.Tensor
    normals: torch.Tensor
    colors: torch.Tensor
    areas: torch.Tensor

    def __len__(self) -> int:
        return int(self.points.shape[0])


def soft_samples(
    source: MeshScene | Geometry | Sequence[Instance],
    count: int,
    *,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> SurfaceSamples:
    """`count` area-uniform, evenly spread samples of a mesh's surface (see
    `pipeline.render.surface.surface_points`) as tensors on `device` for `soft_render` (drawn on the
    CPU with numpy, so every device renders the same samples)."""
    s = surface_points(source, count, seed=seed)

    def t(a):
        return torch.as_tensor(np.asarray(a), dtype=dtype, device=device)

    return SurfaceSamples(t(s.points), t(s.normals), t(s.colors), t(np.full(count, s.area)))


@dataclass(frozen=True)
class SoftPose:
    """B object transforms T = [R | t] diag(exp(log_scale)) (local -> world).

    translation (B, 3); log_scale (B, 3) anisotropic, on the asset's own axes;
    rotation R = delta @ base_rotation with delta = yaw_matrix(yaw) for `yaw` (B,)
    (the upright prior), rotvec_matrix(rotvec) for `rotvec` (B, 3) (full rotation), or
    the identity when neither is given; base_rotation (B, 3, 3) or (3, 3), default I,
    lets the parameters be small corrections around an initial pose.
    """

    translation: torch.Tensor
    log_scale: torch.Tensor
    yaw: torch.Tensor | None = None
    rotvec: torch.Tensor | None = None
    base_rotation: torch.Tensor | None = None

    def __post_init__(self):
        if self.yaw is not None and self.rotvec is not None:
            raise ValueError("give either yaw (upright prior) or rotvec (full rotation), not both")
        B = self.translation.shape[0]
        shapes = {
            "translation": (self.translation, (B, 3)),
            "log_scale": (self.log_scale, (B, 3)),
            "yaw": (self.yaw, (B,)),
            "rotvec": (self.rotvec, (B, 3)),
        }
        for name, (value, shape) in shapes.items():
            if value is not None and tuple(value.shape) != shape:
                raise ValueError(
                    f"SoftPose.{name} must have shape {shape} for B={B} hypotheses, got {tuple(value.shape)}"
                )

    @classmethod
    def around(
        cls,
        T: np.ndarray,
        rotation: str = "yaw",
        *,
        dtype: torch.dtype = torch.float32,
        requires_grad: bool = True,
        device: torch.device | str = "cpu",
    ) -> SoftPose:
        """Poses at (B, 4, 4) or (4, 4) affine transforms T = [R | t] diag(s): R becomes
        base_rotation, t and log s the leaf parameters (on `device`), and the rotation
        correction (`rotation` = "yaw" or "full") starts at zero."""
        if rotation not in ("yaw", "full"):
            raise ValueError(f"rotation must be 'yaw' (upright prior) or 'full', got {rotation!r}")
        T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        parts = [decompose_affine(t) for t in T]
        if any(np.any(s <= 0) for _, _, s in parts):
            raise ValueError("SoftPose needs transforms with positive scales (no reflections)")

        def leaf(a):
            return torch.tensor(np.asarray(a), dtype=dtype, device=device, requires_grad=requires_grad)

        B = len(T)
        delta = leaf(np.zeros(B)) if rotation == "yaw" else leaf(np.zeros((B, 3)))
        return cls(
            translation=leaf(np.stack([t for _, t, _ in parts])),
            log_scale=leaf(np.log(np.stack([s for _, _, s in parts]))),
            yaw=delta if rotation == "yaw" else None,
            rotvec=delta if rotation == "full" else None,
            base_rotation=torch.as_tensor(np.stack([R for R, _, _ in parts]), dtype=dtype, device=device),
        )

    @property
    def batch(self) -> int:
        return int(self.translation.shape[0])

    def parameters(self) -> list[torch.Tensor]:
        """The tensors that define the pose (for an optimiser)."""
        return [p for p in (self.translation, self.log_scale, self.yaw, self.rotvec) if p is not None]

    def rotation(self) -> torch.Tensor:
        """(B, 3, 3) R."""
        if self.yaw is not None:
            R = yaw_matrix(self.yaw)
        elif self.rotvec is not None:
            R = rotvec_matrix(self.rotvec)
        else:
            R = torch.eye(3, dtype=self.translation.dtype, device=self.translation.device).expand(self.batch, 3, 3)
        return R if self.base_rotation is None else R @ self.base_rotation

    def matrix(self) -> torch.Tensor:
        """(B, 4, 4) T."""
        T = torch.zeros(self.batch, 4, 4, dtype=self.translation.dtype, device=self.translation.device)
        T[:, :3, :3] = self.rotation() * torch.exp(self.log_scale)[:, None, :]
        T[:, :3, 3] = self.translation
        T[:, 3, 3] = 1.0
        return T


@dataclass(frozen=True)
class SoftRender:
    """B soft renders: silhouette (B, H, W) in [0, 1); depth (B, H, W) soft z-depth (0
    where no kernel reaches); color (B, H, W, 3) soft colour composited over the
    background with the silhouette; coverage (B, H, W) the layer estimate L."""

    silhouette: torch.Tensor
    depth: torch.Tensor
    color: torch.Tensor
    coverage: torch.Tensor


def soft_render(
    samples: SurfaceSamples,
    pose: SoftPose,
    camera: PinholeCamera,
    *,
    light: Light | None = HEADLIGHT,
    background=(0.0, 0.0, 0.0),
    kernel_scale: float = KERNEL_SCALE,
) -> SoftRender:
    """Splat the samples, moved by each of the B poses, into the pinhole camera, on the
    samples' device (the poses must be on it too)."""
    if not isinstance(camera, PinholeCamera):
        raise TypeError(f"the soft renderer needs a PinholeCamera (e.g. the crop camera), got {type(camera).__name__}")
    dtype, device = samples.points.dtype, samples.points.device
    H, W = camera.height, camera.width
    B, N = pose.batch, len(samples)
    w2c = torch.as_tensor(camera.w2c, dtype=dtype, device=device)
    fx, fy, cx, cy = (float(camera.K[0, 0]), float(camera.K[1, 1]), float(camera.K[0, 2]), float(camera.K[1, 2]))

    R = pose.rotation()  # (B, 3, 3)
    s = torch.exp(pose.log_scale)  # (B, 3)
    A = R * s[:, None, :]
    # Camera-frame points and normals: p_c = Rc (A p + t) + tc.
    M = w2c[:3, :3] @ A  # (B, 3, 3)
    offset = pose.translation @ w2c[:3, :3].T + w2c[:3, 3]
    pc = samples.points @ M.transpose(1, 2) + offset[:, None, :]  # (B, N, 3)
    n_scaled = samples.normals[None] / s[:, None, :]  # A^-T n up to the det factor
    nc = n_scaled @ (w2c[:3, :3] @ R).transpose(1, 2)
    nc = nc / torch.linalg.norm(nc, dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = pc.unbind(-1)
    visible = z > NEAR
    z_safe = torch.where(visible, z, torch.ones_like(z))
    u = fx * x / z_safe + cx
    v = fy * y / z_safe + cy

    # Kernel size from the transformed patch area (module docstring).
    cof = torch.stack([s[:, 1] * s[:, 2], s[:, 0] * s[:, 2], s[:, 0] * s[:, 1]], dim=-1)
    area = samples.areas[None] * torch.linalg.norm(samples.normals[None] * cof[:, None, :], dim=-1)
    a_px = area * (fx * fy) / (z_safe * z_safe)
    sigma = (kernel_scale * torch.sqrt(a_px)).clamp(SIGMA_MIN_PX, SIGMA_MAX_PX)
    view = pc / torch.linalg.norm(pc, dim=-1, keepdim=True).clamp_min(1e-12)
    cos = (nc * view).sum(-1).abs()
    mass = torch.where(visible, a_px * cos / (2.0 * math.pi * _MASS * sigma * sigma), torch.zeros_like(z))

    # Soft z-buffer weights relative to each hypothesis' nearest sample, so exp() stays
    # within exp(-1 / DEPTH_SOFTNESS) (no underflow, even in float32). Depth and colour
    # are ratios in which that reference cancels exactly, so its gradient does too.
    z_vis = torch.where(visible, z, torch.full_like(z, math.inf))
    z_min = z_vis.amin(dim=1, keepdim=True)
    z_max = torch.where(visible, z, z_min).amax(dim=1, keepdim=True)
    tau = (DEPTH_SOFTNESS * (z_max - z_min)).clamp_min(1e-6)
    front = torch.where(visible, torch.exp(-(torch.where(visible, z, z_min) - z_min) / tau), torch.zeros_like(z))

    color = samples.colors[None].expand(B, N, 3)
    if light is not None:
        if light.direction is None:
            lambert = cos
        else:
            to_light = (
                torch.as_tensor(
                    np.asarray(light.direction, dtype=np.float64) / np.linalg.norm(light.direction),
                    dtype=dtype,
                    device=device,
                )
                @ w2c[:3, :3].T
            )
            # Normals turned to face the camera, as the ray caster does.
            facing = torch.where((nc * view).sum(-1, keepdim=True) > 0, -nc, nc)
            lambert = (facing * to_light).sum(-1).clamp_min(0.0)
        color = color * (light.ambient + light.diffuse * lambert)[..., None]
    channels = torch.cat([mass[..., None], front[..., None], (front * z)[..., None], front[..., None] * color], dim=-1)

    # Taps: the n x n pixel centres around each sample that its kernel can reach, with n
    # set per bucket of samples of similar sigma (`_WINDOWS`): a window sized by the
    # batch's largest kernel made every sample pay for the nearest one (a 41 px window
    # for samples that need 5-9). A tap outside a sample's own CUT radius weighs exactly 0,
    # so the bucketing changes no value, only the order of the sums. The canvas is padded
    # by the largest n so no tap needs a bounds test; a window clamped into the padding
    # belongs to a sample whose kernel misses the image.
    radius = CUT * torch.where(visible, sigma, torch.zeros_like(sigma)).detach().clamp_min(SIGMA_MIN_PX)
    need = (torch.floor(2.0 * radius) + 1).reshape(-1)  # (B N,) taps each sample needs
    pad = int(need.max()) if N else 1
    Hp, Wp = H + 2 * pad, W + 2 * pad
    owner = torch.arange(B, device=device).repeat_interleave(N)  # hypothesis of each flattened sample
    u, v, sigma, radius = (a.reshape(-1) for a in (u, v, sigma, radius))
    channels = channels.reshape(B * N, -1)
    parts: list[torch.Tensor] = []
    lo = 0.0
    for hi in (*_WINDOWS, math.inf):
        pick = torch.nonzero((need > lo) & (need <= hi)).reshape(-1)
        lo = hi
        if len(pick) == 0:
            continue
        r = float(radius[pick].max())
        n = int(math.floor(2.0 * r)) + 1
        taps = torch.arange(n, dtype=dtype, device=device)
        uk, vk = u[pick], v[pick]
        px = torch.ceil(uk.detach() - r - 0.5).clamp(-n, W)[:, None] + taps  # (K, n) columns
        py = torch.ceil(vk.detach() - r - 0.5).clamp(-n, H)[:, None] + taps  # (K, n) rows
        inv = 1.0 / (2.0 * sigma[pick] * sigma[pick])
        gx = torch.exp(-((px + 0.5 - uk[:, None]) ** 2) * inv[:, None])
        gy = torch.exp(-((py + 0.5 - vk[:, None]) ** 2) * inv[:, None])
        weight = (gy[:, :, None] * gx[:, None, :] - _TAIL).clamp_min(0.0)  # (K, n, n)
        rows = (owner[pick, None] * Hp + (py.long() + pad)) * Wp  # (K, n)
        index = rows[:, :, None] + (px.long() + pad)[:, None, :]
        parts += [weight.reshape(len(pick), -1), index.reshape(len(pick), -1), channels[pick]]
    acc = _Splat.apply(B * Hp * Wp, channels.shape[1], channels.dtype, device, *parts)
    acc = acc.reshape(B, Hp, Wp, -1)[:, pad : pad + H, pad : pad + W]
    coverage = acc[..., 0]
    silhouette = 1.0 - torch.exp(-BETA * coverage * coverage)
    norm = acc[..., 1]
    reached = norm > 0
    norm = torch.where(reached, norm, torch.ones_like(norm))
    depth = torch.where(reached, acc[..., 2] / norm, torch.zeros_like(norm))
    surface = acc[..., 3:] / norm[..., None]
    bg = torch.as_tensor(background, dtype=dtype, device=device)
    rgb = silhouette[..., None] * surface + (1.0 - silhouette[..., None]) * bg
    return SoftRender(silhouette, depth, rgb, coverage)


class _Splat(torch.autograd.Function):
    """acc[index[k, t]] += weight[k, t] * channels[k] into a (size, C) canvas of `dtype` on `device`,
    over buckets of samples, each given as three tensors: weight (K, T), index (K, T),
    channels (K, C), with T the bucket's taps per sample (no buckets: no samples).

    The same as an index_add of the (K, T, C) products, with a backward written as two
    batched matrix products so the (K, T, C) gradient is never reduced by broadcasting.
    """

    @staticmethod
    def forward(ctx, size: int, C: int, dtype: torch.dtype, device: torch.device, *parts: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(*parts)
        out = torch.zeros(size, C, dtype=dtype, device=device)
        for weight, index, channels in zip(parts[0::3], parts[1::3], parts[2::3], strict=True):
            values = weight[:, :, None] * channels[:, None, :]
            out.index_add_(0, index.reshape(-1), values.reshape(-1, C))
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        parts = ctx.saved_tensors
        grads: list[torch.Tensor | None] = [None, None, None, None]
        for k in range(0, len(parts), 3):
            weight, index, channels = parts[k : k + 3]
            g = grad.index_select(0, index.reshape(-1)).reshape(index.shape + (grad.shape[1],))  # (K, T, C)
            gw = torch.bmm(g, channels[:, :, None])[..., 0] if ctx.needs_input_grad[4 + k] else None
            gc = torch.bmm(weight[:, None, :], g)[:, 0] if ctx.needs_input_grad[6 + k] else None
            grads += [gw, None, gc]
        return tuple(grads)
