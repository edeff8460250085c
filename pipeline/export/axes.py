"""Export axes (conventions sections 5-6): world (Z-up) -> glTF / PLY axes.

Every exported frame is the world frame turned by a fixed rotation C (4x4, no
translation, det +1):

    "z-up"   C = I                 the world frame itself (the authors' PLY files)
    "y-up"   (x, y, z) -> (x, z, -y)   glTF axes: every GLB, and the default PLY axes
    "y-down" (x, y, z) -> (-x, -z, -y) glTF axes turned 180 deg about their Z,
                                   (x, y, z)_gltf -> (-x, -y, z)_gltf (3DGS / SuperSplat habit)

Points: p_export = C p_world. Transforms: an object transform T (asset local frame ->
world, conventions 4) becomes T_export = C T C^-1. The local frame is Z-up like the
world, so C^-1 on the right first turns a local-frame point *expressed in export axes*
(C v) back into the local Z-up frame; hence T_export (C v) = C (T v): the local mesh
written in export axes and moved by T_export lands exactly where the world-frame
placement lands, seen in export axes. That is why a GLB node holds the mesh turned by
C once and T_export as its matrix. Conjugation keeps T's form [R | t] diag(S): C diag(S)
C^-1 is diagonal again (the axes permute), so the node matrix stays TRS-decomposable.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import Pano3DError

AXES: tuple[str, ...] = ("y-up", "z-up", "y-down")

_ROTATIONS = {
    "z-up": np.eye(3),
    "y-up": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    "y-down": np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]]),
}


def world_to_axes(axes: str) -> np.ndarray:
    """(4, 4) rotation C taking world coordinates to the named export axes."""
    try:
        R = _ROTATIONS[axes]
    except KeyError:
        raise Pano3DError(f"unknown export axes {axes!r}; use one of {', '.join(AXES)}") from None
    C = np.eye(4)
    C[:3, :3] = R
    return C


def points_to_axes(points: np.ndarray, axes: str) -> np.ndarray:
    """(N, 3) world points -> (N, 3) points in the export axes."""
    return np.asarray(points, dtype=np.float64) @ world_to_axes(axes)[:3, :3].T


def transform_to_axes(T: np.ndarray, axes: str) -> np.ndarray:
    """(4, 4) local -> world transform -> C T C^-1, the same placement in export axes
    for a local frame expressed in those axes too (see the module docstring)."""
    C = world_to_axes(axes)
    return C @ np.asarray(T, dtype=np.float64) @ C.T


def transform_from_axes(T_export: np.ndarray, axes: str) -> np.ndarray:
    """Inverse of `transform_to_axes`: C^-1 T_export C."""
    C = world_to_axes(axes)
    return C.T @ np.asarray(T_export, dtype=np.float64) @ C
