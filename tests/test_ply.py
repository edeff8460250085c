"""3DGS PLY writer and reader (conventions section 5): exact layout, exact round trip,
export axes, and a strict reader that names what is wrong."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import Pano3DError
from pipeline.export.axes import world_to_axes
from pipeline.export.ply import ply_header, read_ply, write_ply
from pipeline.geometry.gaussians import Gaussians, eval_sh
from pipeline.geometry.transforms import quat_to_matrix

# The INRIA writer's property order, spelled out here independently of the code.
DEG0 = [
    "x",
    "y",
    "z",
    "nx",
    "ny",
    "nz",
    "f_dc_0",
    "f_dc_1",
    "f_dc_2",
    "opacity",
    "scale_0",
    "scale_1",
    "scale_2",
    "rot_0",
    "rot_1",
    "rot_2",
    "rot_3",
]


def random_gaussians(n: int, degree: int, seed: int = 0) -> Gaussians:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Gaussians(
        means=rng.normal(size=(n, 3)),
        log_scales=rng.normal(-3, 0.5, size=(n, 3)),
        quats=q,
        opacity_logits=rng.normal(size=n),
        sh_dc=rng.normal(size=(n, 3)),
        sh_rest=rng.normal(0, 0.2, size=(n, (degree + 1) ** 2 - 1, 3)),
    )


def header_lines(path) -> tuple[list[str], int]:
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    return data[:end].decode("ascii").split("\n")[:-1], len(data) - end


@pytest.mark.parametrize("degree, n_rest", [(0, 0), (3, 45)])
def test_header_is_exactly_the_3dgs_layout(tmp_path, degree, n_rest):
    path = write_ply(random_gaussians(5, degree), tmp_path / "g.ply", "z-up")
    lines, body = header_lines(path)
    assert lines[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 5"]
    assert lines[-1] == "end_header"
    props = lines[3:-1]
    assert all(p.startswith("property float ") for p in props)
    names = [p.split()[2] for p in props]
    assert names == DEG0[:9] + [f"f_rest_{i}" for i in range(n_rest)] + DEG0[9:]
    assert body == 5 * 4 * (17 + n_rest)  # 68 bytes a row at degree 0, 248 at degree 3


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_round_trip_is_exact_in_float32(tmp_path, degree):
    g = random_gaussians(50, degree, seed=degree)
    back = read_ply(write_ply(g, tmp_path / "g.ply", "z-up"))
    assert back.degree == degree
    for field in ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest"):
        got = getattr(back, field)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, np.asarray(getattr(g, field), np.float32), err_msg=field)


def test_rows_are_channel_major_with_zero_normals(tmp_path):
    g = random_gaussians(3, 3)
    k = np.arange(15)
    rest = np.stack([100.0 * c + k for c in range(3)], axis=1)  # (K, 3): value 100 c + k
    g = Gaussians(g.means, g.log_scales, g.quats, g.opacity_logits, g.sh_dc, np.broadcast_to(rest, (3, 15, 3)))
    path = write_ply(g, tmp_path / "g.ply", "z-up")
    _, body = header_lines(path)
    rows = np.frombuffer(path.read_bytes()[-body:], "<f4").reshape(3, 62)
    np.testing.assert_array_equal(rows[:, 3:6], 0.0)
    np.testing.assert_array_equal(
        rows[:, 9:54], np.broadcast_to(np.concatenate([100.0 * c + k for c in range(3)]), (3, 45))
    )
    np.testing.assert_array_equal(rows[:, 58:62], np.asarray(g.quats, np.float32))  # rot_0 is w


def test_export_axes_move_means_covariances_and_sh(tmp_path):
    g = random_gaussians(40, 3)
    world = {
        "z-up": lambda p: p,
        "y-up": lambda p: np.stack([p[:, 0], p[:, 2], -p[:, 1]], 1),
        "y-down": lambda p: np.stack([-p[:, 0], -p[:, 2], -p[:, 1]], 1),
    }
    cov = np.einsum("nij,nj,nkj->nik", quat_to_matrix(g.quats), np.exp(2 * g.log_scales), quat_to_matrix(g.quats))
    rng = np.random.default_rng(1)
    d = rng.normal(size=(40, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for axes, convert in world.items():
        back = read_ply(write_ply(g, tmp_path / f"{axes}.ply", axes))
        np.testing.assert_allclose(back.means, convert(g.means), atol=1e-6, err_msg=axes)
        C = world_to_axes(axes)[:3, :3]
        np.testing.assert_allclose(back.covariances(), C @ cov @ C.T, rtol=1e-4, atol=1e-9, err_msg=axes)
        # The same view-dependent colour when seen along the turned direction.
        np.testing.assert_allclose(
            eval_sh(back.sh_dc, back.sh_rest, d @ C.T), eval_sh(g.sh_dc, g.sh_rest, d), atol=1e-5, err_msg=axes
        )
    # y-down is glTF turned 180 deg about its Z axis.
    y_up = read_ply(tmp_path / "y-up.ply").means
    y_down = read_ply(tmp_path / "y-down.ply").means
    np.testing.assert_allclose(y_down, y_up * [-1, -1, 1], atol=1e-6)


def test_empty_set_writes_a_valid_file(tmp_path):
    back = read_ply(write_ply(random_gaussians(0, 0), tmp_path / "e.ply"))
    assert len(back) == 0 and back.degree == 0


def test_non_finite_values_are_refused(tmp_path):
    g = random_gaussians(4, 0)
    means = g.means.copy()
    means[2, 1] = np.nan
    with pytest.raises(Pano3DError, match="1 of 4 Gaussians"):
        write_ply(Gaussians(means, g.log_scales, g.quats, g.opacity_logits, g.sh_dc, g.sh_rest), tmp_path / "x.ply")


def _write(tmp_path, header: str, body: bytes):
    path = tmp_path / "bad.ply"
    path.write_bytes(header.encode("ascii") + body)
    return path


@pytest.mark.parametrize(
    "mutate, message",
    [
        (
            lambda h, b: (
                h.replace("property float rot_0\n", "").replace(
                    "property float rot_1\n", "property float rot_1\nproperty float rot_0\n"
                ),
                b,
            ),
            "property 13 is 'rot_1', expected 'rot_0'",
        ),
        (lambda h, b: (h.replace("float opacity", "float32 opacity"), b), "must be 'float'"),
        (lambda h, b: (h.replace("binary_little_endian", "ascii"), b), "binary little-endian"),
        (lambda h, b: (h, b + b"\0\0\0\0"), "trailing bytes"),
        (lambda h, b: (h, b[:-4]), "truncated"),
        (lambda h, b: (h.replace("\n", "\r\n"), b), "CR line endings"),
        (
            lambda h, b: (h.replace("property float f_dc_2\n", "property float f_dc_2\nproperty float f_rest_0\n"), b),
            "1 f_rest properties",
        ),
        (lambda h, b: (h.replace("end_header\n", "element face 0\nend_header\n"), b), "unexpected header line"),
        (lambda h, b: ("PLY" + h[3:], b), "not a PLY file"),
    ],
)
def test_reader_rejects_other_layouts(tmp_path, mutate, message):
    good = random_gaussians(2, 0)
    header = ply_header(2, 0).decode("ascii")
    body = write_ply(good, tmp_path / "good.ply", "z-up").read_bytes()[len(header) :]
    header, body = mutate(header, body)
    with pytest.raises(Pano3DError, match=message):
        read_ply(_write(tmp_path, header, body))


def test_reader_accepts_comments(tmp_path):
    g = random_gaussians(2, 1)
    data = write_ply(g, tmp_path / "g.ply", "z-up").read_bytes()
    path = tmp_path / "c.ply"
    path.write_bytes(data.replace(b"ply\n", b"ply\ncomment written by another tool\n", 1))
    np.testing.assert_array_equal(read_ply(path).means, np.asarray(g.means, np.float32))
