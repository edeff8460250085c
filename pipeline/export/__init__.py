"""Composition and export (conventions sections 5-6): scene and object GLBs in glTF
axes, 3DGS PLYs in the export axes, transforms.json and preview images.

Modules, one idea each: `axes` (world -> export axes), `glb` (GLB nodes and
materials), `splats` (Gaussians sampled from placed meshes), `ply` (3DGS PLY writer
and strict reader), `transforms_file` (transforms.json), `previews` (re-rendering,
mask IoU, preview images), `scene_export` (`export_scene`, the entry point).
"""

from pipeline.export.axes import AXES, points_to_axes, transform_from_axes, transform_to_axes, world_to_axes
from pipeline.export.glb import write_object_glb, write_scene_glb
from pipeline.export.ply import read_ply, write_ply
from pipeline.export.scene_export import export_scene
from pipeline.export.splats import gaussians_from_mesh
from pipeline.export.transforms_file import transforms_document, write_transforms

__all__ = [
    "AXES",
    "export_scene",
    "gaussians_from_mesh",
    "points_to_axes",
    "read_ply",
    "transform_from_axes",
    "transform_to_axes",
    "transforms_document",
    "world_to_axes",
    "write_object_glb",
    "write_ply",
    "write_scene_glb",
    "write_transforms",
]
