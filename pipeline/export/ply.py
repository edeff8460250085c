"""3DGS PLY files, exactly the layout of conventions section 5 (the INRIA writer's).

    ply
    format binary_little_endian 1.0
    element vertex N
    property float x ... (one line per property, in this order:)
      x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 f_rest_0 .. f_rest_{3K-1}
      opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3
    end_header
    N rows of little-endian float32, nothing after them

K = (deg+1)^2 - 1 coefficients per channel (deg 0: no f_rest, deg 3: 45), f_rest
channel-major (f_rest_{c*K + k} is channel c, coefficient k), normals zero, scales
log, opacity logit, rot (w, x, y, z). No comments or extra properties: some viewers
reject anything else, and splat-transform (SuperSplat) rejects a file whose size is not
exactly header + N x row.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import Pano3DError
from pipeline.export.axes import world_to_axes
from pipeline.geometry.gaussians import Gaussians, transform_gaussians

_FORMAT = "format binary_little_endian 1.0"
_REST_COUNTS = {3 * ((d + 1) ** 2 - 1): d for d in range(4)}  # 0, 9, 24, 45 -> degree


def ply_properties(degree: int) -> list[str]:
    """The vertex property names of a degree-`degree` 3DGS PLY, in file order."""
    k = (degree + 1) ** 2 - 1
    return (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(3 * k)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )


def ply_header(count: int, degree: int) -> bytes:
    lines = ["ply", _FORMAT, f"element vertex {count}"]
    lines += [f"property float {name}" for name in ply_properties(degree)]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def gaussian_rows(g: Gaussians) -> np.ndarray:
    """(N, 17 + 3K) little-endian float32 rows in file order."""
    n = len(g)
    k = np.asarray(g.sh_rest).shape[1]
    rest = np.asarray(g.sh_rest).transpose(0, 2, 1).reshape(n, 3 * k)  # (N, K, 3) -> channel-major (N, 3K)
    parts = [
        np.asarray(g.means).reshape(n, 3),
        None,  # nx ny nz: zeros
        np.asarray(g.sh_dc).reshape(n, 3),
        rest,
        np.asarray(g.opacity_logits).reshape(n, 1),
        np.asarray(g.log_scales).reshape(n, 3),
        np.asarray(g.quats).reshape(n, 4),
    ]
    # Filled column by column: each part cast straight to float32 (as a float64
    # concatenation cast afterwards would round it), without that float64 copy.
    rows = np.zeros((n, 17 + 3 * k), "<f4")
    start = 0
    for part in parts:
        width = 3 if part is None else part.shape[1]
        if part is not None:
            rows[:, start : start + width] = part
        start += width
    return rows


def to_axes(g: Gaussians, axes: str) -> Gaussians:
    """World-frame Gaussians in the export axes (means, covariances and SH rotated)."""
    C = world_to_axes(axes)
    if np.array_equal(C, np.eye(4)) or len(g) == 0:
        return g  # z-up is the world frame: write the parameters untouched, bit for bit
    return transform_gaussians(g, C)


def write_ply(gaussians: Gaussians, path: str | Path, axes: str = "y-up") -> Path:
    """Write world-frame Gaussians as a 3DGS PLY in the export `axes` ("y-up" glTF,
    "z-up" world, "y-down" 3DGS/SuperSplat). Returns the path."""
    rows = gaussian_rows(to_axes(gaussians, axes))
    bad = int((~np.isfinite(rows)).any(axis=1).sum())
    if bad:
        raise Pano3DError(
            f"{bad} of {len(rows)} Gaussians have NaN or infinite parameters; splat viewers cannot load such a PLY"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        f.write(ply_header(len(rows), gaussians.degree))
        f.write(rows.tobytes())
    return path


def _parse_header(lines: list[str], where: str) -> tuple[int, int]:
    """Header lines (without end_header) -> (vertex count, SH degree); strict."""
    if not lines or lines[0] != "ply":
        raise Pano3DError(f"{where}: not a PLY file (it does not start with 'ply')")
    body = [ln for ln in lines[1:] if not ln.startswith(("comment", "obj_info"))]
    if not body or body[0] != _FORMAT:
        raise Pano3DError(
            f"{where}: expected {_FORMAT!r}, got {body[0] if body else 'nothing'!r}; "
            "3DGS PLY files are binary little-endian"
        )
    parts = body[1].split() if len(body) > 1 else []
    if len(parts) != 3 or parts[:2] != ["element", "vertex"] or not parts[2].isdigit():
        raise Pano3DError(
            f"{where}: expected 'element vertex N' after the format line, got "
            f"{body[1] if len(body) > 1 else 'nothing'!r}"
        )
    count = int(parts[2])
    props = []
    for line in body[2:]:
        fields = line.split()
        if len(fields) != 3 or fields[0] != "property":
            raise Pano3DError(
                f"{where}: unexpected header line {line!r}; a 3DGS PLY has one vertex element of float properties only"
            )
        if fields[1] != "float":
            raise Pano3DError(f"{where}: property {fields[2]} is {fields[1]!r}; every 3DGS property must be 'float'")
        props.append(fields[2])
    n_rest = sum(p.startswith("f_rest_") for p in props)
    if n_rest not in _REST_COUNTS:
        raise Pano3DError(f"{where}: {n_rest} f_rest properties; a degree 0-3 file has 0, 9, 24 or 45")
    degree = _REST_COUNTS[n_rest]
    expected = ply_properties(degree)
    if props != expected:
        i = next((i for i, (a, b) in enumerate(zip(props, expected)) if a != b), min(len(props), len(expected)))
        got = props[i] if i < len(props) else "end of header"
        want = expected[i] if i < len(expected) else "end of header"
        raise Pano3DError(
            f"{where}: property {i} is {got!r}, expected {want!r} (3DGS order: "
            f"x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3)"
        )
    return count, degree


def read_ply(path: str | Path) -> Gaussians:
    """Read a 3DGS PLY written in the layout above (any degree 0-3) into float32
    Gaussians, in the file's axes. Raises Pano3DError naming the first thing that
    does not match the layout, or a size that is not exactly header + N rows."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"\nend_header")
    header = data[: end + len(b"\nend_header")] if end >= 0 else b""
    after = data[len(header) : len(header) + 1]
    if end >= 0 and (b"\r" in header or after == b"\r"):
        raise Pano3DError(f"{path.name}: the header has CR line endings; PLY headers end lines with LF only")
    if end < 0 or after != b"\n":
        raise Pano3DError(f"{path.name}: no 'end_header' line (not a PLY file, or a truncated header)")
    count, degree = _parse_header(header.decode("ascii", errors="replace").split("\n")[:-1], path.name)
    width = len(ply_properties(degree))
    body = data[len(header) + 1 :]
    if len(body) != count * width * 4:
        raise Pano3DError(
            f"{path.name}: {len(body)} data bytes, expected {count} x {width} floats = "
            f"{count * width * 4} (truncated or with trailing bytes)"
        )
    rows = np.frombuffer(body, dtype="<f4").reshape(count, width)
    k = (degree + 1) ** 2 - 1
    o = 9 + 3 * k  # column of opacity

    def cols(a: int, b: int) -> np.ndarray:
        return np.ascontiguousarray(rows[:, a:b], dtype=np.float32)

    rest = rows[:, 9:o].reshape(count, 3, k).transpose(0, 2, 1)  # channel-major -> (N, K, 3)
    return Gaussians(
        means=cols(0, 3),
        log_scales=cols(o + 1, o + 4),
        quats=cols(o + 4, o + 8),
        opacity_logits=cols(o, o + 1)[:, 0].copy(),
        sh_dc=cols(6, 9),
        sh_rest=np.ascontiguousarray(rest, dtype=np.float32),
    )
