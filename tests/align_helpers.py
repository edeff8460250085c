"""Shared helpers of the alignment tests: small panoramas of known objects on a floor,
rendered with the ray caster (real renders, no mocks), and the stages run on them."""

from __future__ import annotations

import math

import numpy as np
import trimesh

from pipeline import registry
from pipeline.assets import AssetLibrary
from pipeline.config import PipelineConfig
from pipeline.geometry.camera import EquirectCamera
from pipeline.geometry.transforms import affine_from_rts, yaw_matrix
from pipeline.render.lighting import Light
from pipeline.render.raycast import RayCaster
from pipeline.scene import Asset, Instance, ObjectResult, Panorama, SceneInputs
from pipeline.stages.base import PipelineState, StageContext

CAMERA_HEIGHT = 1.5
_FLOOR_ID = 1000


def placed_on_floor(
    asset_id: str, yaw_deg: float, distance: float, lon_deg: float, scale: float | None = None
) -> np.ndarray:
    """T of a library asset standing on the floor at a horizontal distance and longitude
    from the camera, turned by yaw_deg, at its typical size (or `scale`)."""
    lib = AssetLibrary.default()
    mesh = lib.load(asset_id)
    s = scale if scale is not None else float(np.max(lib.entry(asset_id).size) / np.max(mesh.extents))
    lon = math.radians(lon_deg)
    z = -CAMERA_HEIGHT - s * mesh.bounds[0][2]
    centre = [distance * math.sin(lon), distance * math.cos(lon), z]
    return affine_from_rts(yaw_matrix(math.radians(yaw_deg)), centre, s)


def render_inputs(
    objects: list[tuple[str, str, np.ndarray]], height: int = 256, camera_height: float = CAMERA_HEIGHT
) -> SceneInputs:
    """A panorama (with ray-length depth and exact masks) of library assets
    [(name, asset_id, T), ...] on a large floor, seen from the origin."""
    lib = AssetLibrary.default()
    floor = trimesh.Trimesh(
        vertices=[
            [-30, -30, -camera_height],
            [30, -30, -camera_height],
            [30, 30, -camera_height],
            [-30, 30, -camera_height],
        ],
        faces=[[0, 1, 2], [0, 2, 3]],
    )
    parts = [(lib.load(a), T, k) for k, (_, a, T) in enumerate(objects)] + [(floor, np.eye(4), _FLOOR_ID)]
    r = RayCaster(parts).render(EquirectCamera(np.eye(4), height), light=Light(ambient=0.6, diffuse=0.4))
    rgb = np.clip(np.round(r.rgb * 255), 0, 255).astype(np.uint8)
    depth = np.where(np.isfinite(r.depth), r.depth, np.nan).astype(np.float32)
    instances = [Instance(name, lib.entry(a).label, r.instance == k) for k, (name, a, _) in enumerate(objects)]
    return SceneInputs(Panorama(rgb, depth=depth), instances, camera_height=camera_height)


def run_stages(
    inputs: SceneInputs,
    config: PipelineConfig,
    backends: dict[str, str],
    tmp_path,
    assets: dict[str, str] | None = None,
) -> PipelineState:
    """Run the named stages in pipeline order on a fresh state; `assets` (name -> library
    id) replaces the generate stage with the exact library meshes."""
    state = PipelineState(inputs=inputs, camera_height=float(inputs.camera_height or 1.6))
    state.objects = {i.name: ObjectResult(i.name, i.label) for i in inputs.instances}
    for stage in ("depth", "crops", "generate", "align", "refine", "physics"):
        if stage == "generate" and assets is not None:
            lib = AssetLibrary.default()
            for name, asset_id in assets.items():
                state.objects[name].asset = Asset(f"library:{asset_id}", lib.load(asset_id))
            continue
        if stage not in backends:
            continue
        ctx = StageContext(stage, config, tmp_path, None, lambda *a, **k: None, lambda: None)
        for key, value in (registry.get(stage, backends[stage]).load()(state, ctx) or {}).items():
            setattr(state, key, value)
    return state


def symmetric_yaws(mesh: trimesh.Trimesh, tol: float = 0.04) -> list[float]:
    """Quarter turns (radians) that map the local-frame mesh onto itself (to tol, in
    units of its largest side; 3000 samples put the noise floor near 0.02)."""
    from pipeline.eval.metrics import chamfer_distance
    from pipeline.geometry.surface import sample_surface

    p = sample_surface(mesh, 3000, seed=0).points
    out = []
    for k in range(4):
        q = p @ yaw_matrix(k * math.pi / 2).T
        if k == 0 or chamfer_distance(p, q) < tol**2:
            out.append(k * math.pi / 2)
    return out


def yaw_error_deg(yaw: float, truth: float, symmetries: list[float]) -> float:
    """Smallest |yaw - truth - sym| over the object's symmetric turns, degrees."""
    return min(abs(math.degrees((yaw - truth - s + math.pi) % (2 * math.pi) - math.pi)) for s in symmetries)
