"""CPU renderers (issue 3; conventions in docs/conventions.md).

- `raycast`: Embree mesh ray caster, pinhole and equirectangular cameras, RGB /
  albedo / depth / instance / normal / alpha (`RenderResult`), optional supersampling.
- `reference`: the V = 4 reference renders of an asset in its local frame.
- `soft`: differentiable soft renderer (torch) for pose optimisation, batched over
  pose hypotheses.
- `splat`: tile-based Gaussian rasterizer, pinhole and equirectangular (cube faces).
- `surface`, `mesh_gaussians`: even surface samples of a mesh, and flat Gaussians on it.
"""

from pipeline.render.lighting import HEADLIGHT, UNLIT, Light
from pipeline.render.mesh_gaussians import surface_gaussians
from pipeline.render.meshscene import MeshScene, build_mesh_scene
from pipeline.render.raycast import RayCaster, render_mesh, render_mesh_views
from pipeline.render.reference import ReferenceViews, reference_cameras, render_reference_views
from pipeline.render.result import RenderResult
from pipeline.render.soft import SoftPose, SoftRender, SurfaceSamples, soft_render, soft_samples
from pipeline.render.splat import SplatRender, render_gaussians
from pipeline.render.surface import SurfacePoints, surface_points

__all__ = [
    "HEADLIGHT",
    "UNLIT",
    "Light",
    "MeshScene",
    "build_mesh_scene",
    "RayCaster",
    "RenderResult",
    "render_mesh",
    "render_mesh_views",
    "ReferenceViews",
    "reference_cameras",
    "render_reference_views",
    "SoftPose",
    "SoftRender",
    "SurfaceSamples",
    "soft_samples",
    "soft_render",
    "SplatRender",
    "render_gaussians",
    "surface_gaussians",
    "SurfacePoints",
    "surface_points",
]
