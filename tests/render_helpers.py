"""Shared fixtures of the renderer tests: procedural meshes and the Kenney models.

Kenney GLBs come from the packaged library (pipeline/assets/data/kenney) when it is
there, else from ../shared/assets/kenney-furniture; tests that need them skip when
neither exists.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from trimesh.visual.material import PBRMaterial
from trimesh.visual.texture import TextureVisuals

REPO = Path(__file__).resolve().parents[1]
KENNEY_DIRS = (REPO / "pipeline" / "assets" / "data" / "kenney", REPO.parent / "shared" / "assets" / "kenney-furniture")


def kenney_path(name: str) -> Path:
    for folder in KENNEY_DIRS:
        path = folder / f"{name}.glb"
        if path.is_file():
            return path
    pytest.skip(f"Kenney model {name}.glb not found in {', '.join(map(str, KENNEY_DIRS))}")


def kenney_names() -> list[str]:
    for folder in KENNEY_DIRS:
        names = sorted(p.stem for p in folder.glob("*.glb"))
        if names:
            return names
    return []


def kenney_local(name: str) -> trimesh.Trimesh:
    """The model in the asset local frame (+Z up, centred, largest side 1)."""
    from pipeline.assets import load_mesh_file, normalize_to_local_frame

    return normalize_to_local_frame(load_mesh_file(kenney_path(name)), up="+y")


def checker_image(squares: int = 8, texels: int = 8) -> np.ndarray:
    """(squares*texels)^2 RGB uint8 image; square (row i, column j) has colour
    (j / (squares-1), i / (squares-1), 0.25 + 0.5 * ((i + j) % 2))."""
    i, j = np.mgrid[0:squares, 0:squares]
    colours = np.stack([j / (squares - 1), i / (squares - 1), 0.25 + 0.5 * ((i + j) % 2)], axis=-1)
    img = np.repeat(np.repeat(colours, texels, axis=0), texels, axis=1)
    return np.round(img * 255).astype(np.uint8)


def checker_quad(image: np.ndarray) -> trimesh.Trimesh:
    """Unit quad in the plane y = 0 (x, z in [-0.5, 0.5]) facing -Y, textured with
    `image` upright: image top at z = +0.5, image left at x = -0.5."""
    vertices = np.array([[-0.5, 0, -0.5], [0.5, 0, -0.5], [0.5, 0, 0.5], [-0.5, 0, 0.5]], dtype=np.float64)
    faces = np.array([[0, 2, 1], [0, 3, 2]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)  # trimesh: v up
    material = PBRMaterial(baseColorTexture=Image.fromarray(image), metallicFactor=0.0)
    return trimesh.Trimesh(vertices, faces, visual=TextureVisuals(uv=uv, material=material), process=False)


def slab_hits(origin: np.ndarray, dirs: np.ndarray, T: np.ndarray, half: np.ndarray):
    """Analytic first hits of rays (origin (3,), dirs (N, 3)) with the box
    [-half, half] moved by the rigid T (4, 4): t (N,) (inf for a miss) and unit
    world normals (N, 3) facing the ray."""
    R, c = T[:3, :3], T[:3, 3]
    o = R.T @ (origin - c)
    d = dirs @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    near = np.minimum(t1, t2)
    tmin = near.max(axis=1)
    tmax = np.maximum(t1, t2).min(axis=1)
    inside = np.all(np.abs(o) < half)
    t_hit = np.where(inside, tmax, tmin)
    hit = (tmax >= np.maximum(tmin, 0)) & (t_hit > 0)
    axis = np.argmax(near, axis=1) if not inside else np.argmin(np.maximum(t1, t2), axis=1)
    n = np.zeros_like(d)
    n[np.arange(len(d)), axis] = -np.sign(d[np.arange(len(d)), axis])
    return np.where(hit, t_hit, np.inf), n @ R.T


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((np.asarray(a, np.float64) - b) ** 2)))
