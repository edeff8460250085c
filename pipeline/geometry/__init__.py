"""Geometry core: equirectangular mapping, pinhole crop cameras, crops, depth,
transforms and Gaussians, exactly as in docs/conventions.md. Oriented boxes
(`pipeline.geometry.boxes`, on shapely) and the one surface sampler
(`pipeline.geometry.surface`) are imported from their own modules."""

from pipeline.geometry.camera import EquirectCamera, PinholeCamera, intrinsics_from_fov, look_rotation
from pipeline.geometry.crop import crop_for_mask, paste_to_equirect, perspective_crop, perspective_crops
from pipeline.geometry.depth import (
    backproject_equirect,
    backproject_pinhole,
    ray_length_to_zdepth,
    zdepth_to_ray_length,
)
from pipeline.geometry.equirect import (
    direction_to_lonlat,
    direction_to_pixel,
    lonlat_to_direction,
    lonlat_to_pixel,
    pixel_to_direction,
    pixel_to_lonlat,
    wrap_lon,
)
from pipeline.geometry.gaussians import Gaussians, eval_sh, rotate_sh, transform_gaussians
from pipeline.geometry.transforms import (
    affine_from_rts,
    decompose_affine,
    local_to_world,
    matrix_to_quat,
    quat_to_matrix,
    se3_exp,
    se3_inverse,
    se3_log,
    transform_points,
    upright,
    yaw_matrix,
)

__all__ = [
    "EquirectCamera",
    "PinholeCamera",
    "intrinsics_from_fov",
    "look_rotation",
    "crop_for_mask",
    "paste_to_equirect",
    "perspective_crop",
    "perspective_crops",
    "backproject_equirect",
    "backproject_pinhole",
    "ray_length_to_zdepth",
    "zdepth_to_ray_length",
    "direction_to_lonlat",
    "direction_to_pixel",
    "lonlat_to_direction",
    "lonlat_to_pixel",
    "pixel_to_direction",
    "pixel_to_lonlat",
    "wrap_lon",
    "Gaussians",
    "eval_sh",
    "rotate_sh",
    "transform_gaussians",
    "affine_from_rts",
    "decompose_affine",
    "local_to_world",
    "matrix_to_quat",
    "quat_to_matrix",
    "se3_exp",
    "se3_inverse",
    "se3_log",
    "transform_points",
    "upright",
    "yaw_matrix",
]
