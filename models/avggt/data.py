"""Training samples from synthetic rooms (issue 21, part 2).

A room seed goes through the product's own parts: `pano3d synth`'s generator renders the
room, the pipeline runs its stages up to `generate` (the crop stage cuts each
instance's aligner crop with its camera and depth; the `oracle` or `library-loo`
generator returns the asset, so the shape differs from the truth), and the reference
renders of the asset come from `pipeline.render.reference`. The label is the object
transform of that asset:

- `oracle`: exact. The oracle's asset is an affine image M of the ground-truth asset
  (quarter turn, per-axis stretch, re-normalisation), so the placement is T_gt inv(M);
  M is solved from the vertices, which the distortion keeps in order.
- `library-loo`: the pseudo-geometry fit to the ground-truth mesh
  (`pipeline.align.pseudo_geometry.fit_to_mesh`, the paper's label generator), which costs
  seconds per object, hence the cache.

Every room's samples are cached in one .npz in the data folder, so a rerun, a resume or
a second model reads them back instead of rendering again.
"""

from __future__ import annotations

import json
import tempfile
import zlib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from pipeline.errors import Pano3DError

GENERATORS = ("oracle", "library-loo")
#: Surface points per object kept for the Chamfer loss.
POINTS = 512
#: An oracle asset is an exact affine image of its ground truth below this vertex residual (asset units).
EXACT_RESIDUAL = 1e-5


@dataclass(frozen=True)
class Samples:
    """N objects, V reference renders, views side x side.

    images (N, 1+V, side, side, 3) float32 in [0, 1]: frame 0 the crop (white outside
    its mask), frames 1..V the renders (on white); masks (N, 1+V, side, side) bool;
    depths (N, 1+V, side, side) float32 z-depth, NaN unknown (crop: metres, inside the
    mask only; renders: asset units); crop_c2w (N, 4, 4) world; crop_fov (N, 2) and
    render_fov (N, V, 2) radians (FoV_h, FoV_w); render_c2w (N, V, 4, 4) local frame;
    T (N, 4, 4) label, local -> world; asset_points (N, P, 3) local; gt_points (N, P, 3)
    world (the ground-truth surface); room (N,) seed; exact (N,) bool (label exact).
    """

    images: np.ndarray
    masks: np.ndarray
    depths: np.ndarray
    crop_c2w: np.ndarray
    crop_fov: np.ndarray
    render_c2w: np.ndarray
    render_fov: np.ndarray
    T: np.ndarray
    asset_points: np.ndarray
    gt_points: np.ndarray
    room: np.ndarray
    exact: np.ndarray

    def __len__(self) -> int:
        return len(self.T)

    @staticmethod
    def concat(parts: list[Samples]) -> Samples:
        parts = [p for p in parts if len(p)]
        if not parts:
            raise Pano3DError(
                "no training samples: the rooms had no object the generator could place; use more room seeds"
            )
        return Samples(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Samples)})

    def save(self, path: Path) -> None:
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **{f.name: getattr(self, f.name) for f in fields(Samples)})
        tmp.replace(path)

    @staticmethod
    def load(path: Path) -> Samples:
        with np.load(path) as z:
            return Samples(**{f.name: z[f.name] for f in fields(Samples)})


@dataclass(frozen=True)
class RoomSettings:
    """How rooms are made: panorama height, objects asked for, view side (the model's
    img_size), and the budget of the pseudo-geometry fit for `library-loo` labels."""

    side: int = 224
    pano_size: int = 512
    n_objects: int = 8
    fit_starts: int = 4
    fit_iterations: int = 40

    def key(self, seed: int, generator: str) -> str:
        digest = zlib.crc32(
            json.dumps([self.side, self.pano_size, self.n_objects, self.fit_starts, self.fit_iterations]).encode()
        )
        return f"room-{seed}-{generator}-{digest:08x}.npz"


def _exact_oracle_label(gt_local, asset_mesh, T_gt: np.ndarray) -> np.ndarray | None:
    """T_gt inv(M) where asset = M gt_local (affine, solved from the vertices); None when
    the vertices do not correspond."""
    x = np.asarray(gt_local.vertices, dtype=np.float64)
    y = np.asarray(asset_mesh.vertices, dtype=np.float64)
    if x.shape != y.shape:
        return None
    xh = np.c_[x, np.ones(len(x))]
    sol, *_ = np.linalg.lstsq(xh, y, rcond=None)  # y = xh @ sol
    M = np.eye(4)
    M[:3, :] = sol.T
    if np.abs(xh @ sol - y).max() > EXACT_RESIDUAL:
        return None
    return T_gt @ np.linalg.inv(M)


def _label(
    generator: str, asset_mesh, gt_local, T_gt: np.ndarray, gt_world, settings: RoomSettings, seed: int
) -> tuple[np.ndarray, bool]:
    if generator == "oracle":
        T = _exact_oracle_label(gt_local, asset_mesh, T_gt)
        if T is not None:
            return T, True
    from pipeline.align.pseudo_geometry import FitSettings, fit_to_mesh

    fit = FitSettings(
        starts=settings.fit_starts, coarse_iterations=settings.fit_iterations, fine_iterations=settings.fit_iterations
    )
    return fit_to_mesh(asset_mesh, gt_world, seed=seed, settings=fit).T, False


def build_room(seed: int, generator: str, settings: RoomSettings) -> Samples:
    """The samples of one room seed with one generator (rendering and labelling them)."""
    from models.avggt.inputs import object_views
    from pipeline.assets import AssetLibrary
    from pipeline.config import load_config
    from pipeline.geometry.surface import sample_surface
    from pipeline.geometry.transforms import transform_points
    from pipeline.io import load_inputs
    from pipeline.runner import Pipeline
    from pipeline.synth.scene import generate_scene, write_scene

    if generator not in GENERATORS:
        raise Pano3DError(f"unknown training generator {generator!r}; use one of {', '.join(GENERATORS)}")
    lib = AssetLibrary.default()
    # The crop stage's smallest side is 64; smaller views are resized from it.
    cfg = load_config(None, [f"generate.backend={generator}", f"crops.size={max(settings.side, 64)}", f"seed={seed}"])
    with tempfile.TemporaryDirectory(prefix="avggt-room-") as tmp:
        folder = write_scene(
            generate_scene(seed, n_objects=settings.n_objects, size=settings.pano_size), Path(tmp) / "scene"
        )
        inputs = load_inputs(str(folder), config=cfg.inputs)
        state, _ = Pipeline(cfg).run_stages(inputs, Path(tmp) / "work", until="generate")
    if inputs.gt is None:  # write_scene always writes gt.json
        raise Pano3DError(f"the synthetic room of seed {seed} has no gt.json")
    gt = {i["name"]: i for i in inputs.gt["instances"]}
    rows: dict[str, list] = {f.name: [] for f in fields(Samples)}
    for name, obj in sorted(state.objects.items()):
        view = state.crops.get(name)
        if obj.status == "failed" or obj.asset is None or obj.asset.mesh is None or view is None or name not in gt:
            continue
        T_gt = np.asarray(gt[name]["T"], dtype=np.float64)
        gt_local = lib.load(gt[name]["asset"])
        gt_world = gt_local.copy()
        gt_world.apply_transform(T_gt)
        T, exact = _label(generator, obj.asset.mesh, gt_local, T_gt, gt_world, settings, seed)
        views = object_views(view, obj.asset.mesh, settings.side)
        for key, value in views.items():
            rows[key].append(value)
        rows["T"].append(T)
        rows["asset_points"].append(sample_surface(obj.asset.mesh, POINTS, seed=0).points)
        rows["gt_points"].append(transform_points(T_gt, sample_surface(gt_local, POINTS, seed=0).points))
        rows["room"].append(seed)
        rows["exact"].append(exact)
    if not rows["T"]:
        return Samples(**{k: np.zeros((0,)) for k in rows})
    dtypes = {"masks": bool, "room": np.int64, "exact": bool}
    return Samples(**{k: np.asarray(v, dtype=dtypes.get(k, np.float32)) for k, v in rows.items()})


def room_samples(seeds: list[int], generators: list[str], settings: RoomSettings, cache: Path, log=print) -> Samples:
    """The samples of every (seed, generator), built once and then read from `cache`."""
    cache.mkdir(parents=True, exist_ok=True)
    parts = []
    for seed in seeds:
        for generator in generators:
            path = cache / settings.key(seed, generator)
            if path.exists():
                parts.append(Samples.load(path))
                continue
            part = build_room(seed, generator, settings)
            if len(part):
                part.save(path)
            log(f"room {seed} ({generator}): {len(part)} object(s)")
            parts.append(part)
    return Samples.concat(parts)
