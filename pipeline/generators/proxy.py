"""The box proxy: what stands in for an object whose kind the library lacks (issue 26).

A library asset of another kind (a trash can for a filing cabinet, a mouse for a
backpack) looks like an answer and is not one. When the library has no asset of an
instance's label but the size table knows the label (`pipeline.priors.sizes`), its
shape is a box of the label's typical proportions (width x depth x height, so the
aligner scales it to the typical size), coloured from the crop: its front face (-Y,
facing the crop's camera) shows the object's pixels, stretched over the face, and the
other faces the object's median colour. Without such a label there is nothing to size
a box by, and the library's best stand-in is used (and reported).

The mesh is the unit box subdivided SUBDIVISIONS times (watertight, vertex colours),
in the asset local frame (largest side 1, front -Y). `Asset.source` is "proxy:box",
its score 0: it matches nothing.
"""

from __future__ import annotations

import numpy as np
import trimesh

from pipeline.generators.base import HINT_SIZE, HINT_YAW
from pipeline.scene import Asset, CropView

#: Subdivisions of the box (each splits every triangle in four): 3072 faces, enough
#: vertices on the front face to show the crop's colours.
SUBDIVISIONS = 4
SOURCE = "proxy:box"


def _front_colours(rgba: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(K, 3) uint8 colours of the object's pixels in the generator crop (h, w, 4) at
    (u, v) in [0, 1]^2 over its mask's bounding box (u right, v down); pixels outside the
    mask take the object's median colour."""
    alpha = rgba[..., 3] > 127
    rows, cols = np.nonzero(alpha)
    median = np.median(rgba[alpha][:, :3], axis=0).astype(np.uint8)
    r = np.clip(np.round(rows.min() + v * (rows.max() - rows.min())).astype(int), 0, rgba.shape[0] - 1)
    c = np.clip(np.round(cols.min() + u * (cols.max() - cols.min())).astype(int), 0, rgba.shape[1] - 1)
    return np.where(alpha[r, c][:, None], rgba[r, c, :3], median)


def box_proxy(view: CropView, size: np.ndarray) -> Asset:
    """The proxy of one instance (module docstring); size (3,): the label's typical
    (width, depth, height) metres."""
    size = np.asarray(size, dtype=np.float64)
    box = trimesh.creation.box(extents=size / size.max())
    vertices, faces = box.vertices, box.faces
    for _ in range(SUBDIVISIONS):
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    rgba = np.asarray(view.rgba)
    alpha = rgba[..., 3] > 127
    colours = np.tile(np.r_[np.median(rgba[alpha][:, :3], axis=0), 255.0], (len(vertices), 1)).astype(np.uint8)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    front = np.isclose(vertices[:, 1], lo[1])
    u = (vertices[front, 0] - lo[0]) / (hi[0] - lo[0])
    v = (hi[2] - vertices[front, 2]) / (hi[2] - lo[2])
    colours[front, :3] = _front_colours(rgba, u, v)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colours)
    return Asset(source=SOURCE, mesh=mesh, score=0.0, hints={HINT_SIZE: tuple(float(s) for s in size), HINT_YAW: 0.0})
