"""The `depth-lift` generator: a closed, coloured mesh straight from the crop's depth.

1. Samples: the crop's pixel centres on a grid of stride s (chosen so at most
   MAX_SAMPLES fall in the mask), back-projected with their z-depth to world points
   and coloured from the crop.
2. Front surface: every grid cell whose four corners are valid samples becomes two
   triangles facing the camera, unless one of its edges is a depth discontinuity: a
   depth step larger than SLANT times the samples' lateral spacing (a surface steeper
   than atan(SLANT) = 83 deg to the view ray is taken for a jump between surfaces).
   A corner shared by two diagonal cells only is split in two, so the surface is a
   manifold with simple boundary loops.
3. Closing: the front surface is copied THICKNESS further along each sample's view
   ray (the back, reversed), and every boundary edge is joined to its copy by a quad.
   Each edge then has exactly two faces, consistently wound: the mesh is watertight.
4. Normalised to the asset local frame with the visible side as the front (-Y): the
   local frame is the world frame turned about Z so that -Y points back along the
   crop's viewing direction; the hint T maps it back where the crop saw it.

The thickness is the smaller horizontal side of the label's library entries (median),
else of its typical size (the size table), or `thickness_fraction` of the lifted
surface's width when neither knows the label.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

from pipeline.assets import AssetLibrary
from pipeline.errors import DEPTH_INPUT, Pano3DError
from pipeline.generators.base import HINT_SIZE, HINT_T, HINT_YAW
from pipeline.geometry import affine_from_rts, yaw_matrix
from pipeline.scene import Asset, CropView

MAX_SAMPLES = 12_000
SLANT = 8.0
MIN_CELLS = 4
#: Metres: a surface seen edge-on still gets a body.
MIN_THICKNESS = 0.01


def _grid(view: CropView, max_samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Grid samples: world points (gh, gw, 3), unit rays (gh, gw, 3), z (gh, gw) NaN
    where invalid, colours (gh, gw, 3) uint8, and the stride."""
    mask = np.asarray(view.mask, bool)
    stride = max(1, math.ceil(math.sqrt(mask.sum() / max_samples)))
    cam = view.camera
    rows = np.arange(stride // 2, cam.height, stride)
    cols = np.arange(stride // 2, cam.width, stride)
    z = np.asarray(view.depth, dtype=np.float64)[np.ix_(rows, cols)]
    ok = mask[np.ix_(rows, cols)] & np.isfinite(z) & (z > 0)
    z = np.where(ok, z, np.nan)
    rays_cam = cam.pixel_rays()[np.ix_(rows, cols)]  # z = 1
    rays = rays_cam @ cam.c2w[:3, :3].T
    points = cam.center + rays * z[..., None]
    unit = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    return points, unit, z, np.asarray(view.image)[np.ix_(rows, cols)], stride


def _cells(z: np.ndarray, step_px: float) -> np.ndarray:
    """(gh-1, gw-1) bool: cells with four valid corners and no discontinuous edge."""

    def smooth(a, b):
        spacing = np.fmin(a, b) * step_px
        with np.errstate(invalid="ignore"):
            return np.abs(a - b) <= SLANT * spacing

    h = smooth(z[:, :-1], z[:, 1:])  # (gh, gw-1)
    v = smooth(z[:-1, :], z[1:, :])  # (gh-1, gw)
    return h[:-1, :] & h[1:, :] & v[:, :-1] & v[:, 1:]


def _front_faces(cells: np.ndarray, gw: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangles (F, 3) facing the camera over the valid cells, indexing grid vertices
    r * gw + c and, for split diagonal corners, extra vertices; and (V',) the grid
    index each extra vertex copies."""
    ch, cw = cells.shape
    r, c = np.nonzero(cells)
    a, b = r * gw + c, r * gw + c + 1
    d0, d1 = (r + 1) * gw + c, (r + 1) * gw + c + 1
    padded = np.pad(cells, 1)
    # Corner (r, c) of cell (r, c) is a pinch when only the cell and its upper-left
    # neighbour hold it; corner (r, c + 1) when only the cell and its upper-right do.
    ul, up, left = padded[r, c], padded[r, c + 1], padded[r + 1, c]
    ur, right = padded[r, c + 2], padded[r + 1, c + 2]
    pinch_a = ul & ~up & ~left
    pinch_b = ur & ~up & ~right
    n_grid = (ch + 1) * gw
    copies = np.concatenate([a[pinch_a], b[pinch_b]])
    a = a.copy()
    b = b.copy()
    a[pinch_a] = n_grid + np.arange(pinch_a.sum())
    b[pinch_b] = n_grid + pinch_a.sum() + np.arange(pinch_b.sum())
    faces = np.concatenate([np.stack([a, d0, b], 1), np.stack([b, d0, d1], 1)])
    return faces, copies


def _boundary(faces: np.ndarray) -> np.ndarray:
    """(E, 2) directed edges used by exactly one face, as that face runs them."""
    edges = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = np.sort(edges, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return edges[counts[inverse.ravel()] == 1]


def lift_surface(
    view: CropView, thickness: float | None = None, thickness_fraction: float = 0.5, max_samples: int = MAX_SAMPLES
) -> tuple[trimesh.Trimesh, int, float]:
    """The closed mesh in world metres, how many of its first faces are the visible
    surface, and the share of the mask's samples it covers.

    thickness: metres along the view rays (None: thickness_fraction of the surface's width).
    """
    if view.depth is None:
        raise Pano3DError(
            f"depth-lift needs depth: give {DEPTH_INPUT} or choose a depth "
            "backend that estimates it, or use another generator"
        )
    points, unit, z, colours, stride = _grid(view, max_samples)
    cells = _cells(z, stride / float(view.camera.K[0, 0]))
    if cells.sum() < MIN_CELLS:
        raise Pano3DError(
            "depth-lift: the depth inside this mask is unknown or too fragmented to lift a surface "
            f"({int(cells.sum())} usable cells); check the depth map or use the library generator"
        )
    gh, gw = z.shape
    faces, copies = _front_faces(cells, gw)
    grid_index = np.concatenate([np.arange(gh * gw), copies])
    used, faces = np.unique(faces, return_inverse=True)
    faces = faces.reshape(-1, 3)
    src = grid_index[used]
    front = points.reshape(-1, 3)[src]
    rays = unit.reshape(-1, 3)[src]
    if thickness is None:
        horizontal = front[:, :2] - front[:, :2].mean(axis=0)
        across = np.array([-rays[:, 1].mean(), rays[:, 0].mean()])
        width = float(np.ptp(horizontal @ (across / max(np.linalg.norm(across), 1e-12))))
        thickness = thickness_fraction * max(width, MIN_THICKNESS)
    n = len(front)
    edges = _boundary(faces)
    a, b = edges[:, 0], edges[:, 1]
    sides = np.concatenate([np.stack([b, a, a + n], 1), np.stack([b, a + n, b + n], 1)])
    back = faces[:, [0, 2, 1]] + n
    rgba = np.concatenate([colours.reshape(-1, 3)[src], np.full((n, 1), 255, np.uint8)], axis=1)
    mesh = trimesh.Trimesh(
        vertices=np.concatenate([front, front + thickness * rays]),
        faces=np.concatenate([faces, back, sides]),
        vertex_colors=np.concatenate([rgba, rgba]),
        process=False,
    )
    valid = np.isfinite(z)
    coverage = float(np.isin(np.flatnonzero(valid.ravel()), src).mean()) if valid.any() else 0.0
    return mesh, len(faces), coverage


def to_local_frame(mesh: trimesh.Trimesh, lon_deg: float) -> tuple[trimesh.Trimesh, np.ndarray]:
    """The world-frame mesh in the asset local frame with -Y back along world longitude
    lon_deg (the crop's viewing direction), and T (4, 4) local -> world."""
    R = yaw_matrix(math.radians(-lon_deg))
    q = np.asarray(mesh.vertices) @ R  # R^T p, row-wise
    lo, hi = q.min(axis=0), q.max(axis=0)
    centre = (lo + hi) / 2.0
    side = float((hi - lo).max())
    local = mesh.copy()
    local.vertices = (q - centre) / side
    return local, affine_from_rts(R, R @ centre, side)


def thickness_prior(library: AssetLibrary | None, label: str | None) -> float | None:
    """Median smaller horizontal side (metres) of the library entries matching label,
    else that of the label's typical size (`pipeline.priors.sizes`); None when neither
    knows the label."""
    from pipeline.priors.sizes import typical_size

    if not label:
        return None
    sizes = [min(library.entry(i).size[:2]) for i in library.find(label)] if library is not None else []
    if sizes:
        return float(np.median(sizes))
    typical = typical_size(label)
    return None if typical is None else float(min(typical[:2]))


class DepthLiftGenerator:
    """Lifts the crop's depth to a closed mesh (see the module docstring); deterministic."""

    name = "depth-lift"

    def __init__(
        self, library: AssetLibrary | None = None, thickness_fraction: float = 0.5, max_samples: int = MAX_SAMPLES
    ) -> None:
        self.library = library
        self.thickness_fraction = thickness_fraction
        self.max_samples = max_samples

    def generate(self, view: CropView, label: str | None, seed: int) -> list[Asset]:
        mesh, _, coverage = lift_surface(
            view, thickness_prior(self.library, label), self.thickness_fraction, self.max_samples
        )
        local, T = to_local_frame(mesh, view.lon_deg)
        size = tuple(float(e) for e in local.extents * np.linalg.norm(T[:3, 0]))
        return [
            Asset(source="depth-lift", mesh=local, score=coverage, hints={HINT_T: T, HINT_SIZE: size, HINT_YAW: 0.0})
        ]
