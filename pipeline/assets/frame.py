"""The asset local frame (conventions section 4) and the rotation into it.

Local frame: +Z up, centred on the bounding-box centre, uniformly scaled so the largest
bounding-box side is 1 (the mesh lies in [-0.5, 0.5]^3), front facing -Y.

A source file states its own axes: which signed axis is up (glTF: "+y") and which is
the object's front (Kenney and most glTF exporters: "+z"). The rotation R maps
up -> +Z and front -> -Y; the remaining axis follows from right-handedness, so
R = rows (up x front, -front, up). For glTF (up +y, front +z) this is the usual
glTF -> world conversion (x, y, z) -> (x, -z, y).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pipeline.errors import Pano3DError

if TYPE_CHECKING:
    import trimesh

_AXES = {"x": 0, "y": 1, "z": 2}

#: The front a file most likely has when only its up axis is known.
DEFAULT_FRONT = {"+y": "+z", "-y": "-z", "+z": "-y", "-z": "+y", "+x": "-y", "-x": "+y"}


def axis_vector(axis: str) -> np.ndarray:
    """Unit vector (3,) of a signed axis name: "x", "+y", "-z", ... (no sign means +)."""
    name = axis.strip().lower()
    sign = -1.0 if name.startswith("-") else 1.0
    letter = name.lstrip("+-")
    if letter not in _AXES or len(name) - len(letter) > 1:
        raise Pano3DError(f"axis {axis!r} is not one of x, y, z with an optional sign (e.g. '+y', '-z')")
    v = np.zeros(3)
    v[_AXES[letter]] = sign
    return v


def canonical_axis(axis: str) -> str:
    """Signed axis name in the form "+y" / "-z" (validates it)."""
    v = axis_vector(axis)
    i = int(np.argmax(np.abs(v)))
    return ("+" if v[i] > 0 else "-") + "xyz"[i]


def rotation_to_local(up: str = "+y", front: str | None = None) -> np.ndarray:
    """3x3 rotation taking the file's up axis to +Z and its front axis to -Y.

    front defaults to DEFAULT_FRONT[up] (glTF: +Z). Raises Pano3DError when front is
    parallel to up.
    """
    up_c = canonical_axis(up)
    front_c = canonical_axis(front) if front is not None else DEFAULT_FRONT[up_c]
    u, f = axis_vector(up_c), axis_vector(front_c)
    if abs(float(u @ f)) > 0.5:
        raise Pano3DError(f"front axis {front_c} is parallel to up axis {up_c}; give a front perpendicular to up")
    return np.stack([np.cross(u, f), -f, u])


def local_frame_transform(vertices: np.ndarray, up: str = "+y", front: str | None = None) -> np.ndarray:
    """The (4, 4) similarity taking (V, 3) vertices in a file's axes (signed `up` and
    `front`, see rotation_to_local) to the asset local frame: +Z up, front -Y,
    bounding-box centre at the origin, largest bounding-box side 1."""
    R = rotation_to_local(up, front)
    rotated = np.asarray(vertices, dtype=np.float64) @ R.T
    lo, hi = rotated.min(axis=0), rotated.max(axis=0)
    side = float((hi - lo).max())
    if not np.isfinite(side) or side <= 0.0:
        raise Pano3DError("the mesh has a degenerate bounding box (all vertices coincide or are not finite)")
    T = np.eye(4)
    T[:3, :3] = R / side
    T[:3, 3] = -(lo + hi) / 2.0 / side
    return T


def normalize_to_local_frame(mesh: trimesh.Trimesh, up: str = "+y", front: str | None = None) -> trimesh.Trimesh:
    """A copy of mesh in the asset local frame (`local_frame_transform`); visuals
    (colours, uv, materials) are kept."""
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise Pano3DError("the mesh has no faces; a surface mesh is needed (point clouds are not assets)")
    out = mesh.copy()
    out.apply_transform(local_frame_transform(mesh.vertices, up, front))
    return out
