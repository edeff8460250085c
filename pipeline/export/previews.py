"""Re-rendering the composed scene from the panorama centre: silhouettes for the mask
IoU, and the three preview images.

The panorama's optical centre is the world origin (conventions 1), so every view here
is an `EquirectCamera` with the identity pose. Instance ids in a `SceneCaster` are the
objects' indices in `SceneResult.objects`; the room mesh, when present, gets ROOM_ID so
it occludes objects behind walls exactly as in the input panorama.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from pipeline.errors import Pano3DError
from pipeline.export.glb import check_transform, exportable
from pipeline.geometry.boxes import oriented_box_of_mesh
from pipeline.geometry.camera import EquirectCamera
from pipeline.preview import mask_overlay, palette, topdown
from pipeline.render.raycast import RayCaster
from pipeline.render.rays import ray_directions
from pipeline.scene import ObjectResult, SceneInputs, SceneResult

ROOM_ID = 1 << 20
#: Largest preview heights: outlines want detail, the shaded render is a quick look,
#: ray cast once per pixel (the web page shows it at most 24rem tall, under 512 device
#: pixels on most screens: 2 x 2 supersampling cost 4 x the rays for detail not shown).
OVERLAY_HEIGHT = 1024
RENDER_HEIGHT = 512
RENDER_BACKGROUND = (0.85, 0.85, 0.85)
#: Floor-plan margin around the objects when there is no room layout, metres.
EXTENT_MARGIN = 0.5


def shown_objects(result: SceneResult) -> list[tuple[int, ObjectResult]]:
    """(index in result.objects, object) of the objects with a mesh to show."""
    shown = {id(o) for o in exportable(result.objects)}
    return [(k, o) for k, o in enumerate(result.objects) if id(o) in shown]


@dataclass
class SceneCaster:
    """A ray caster over the placed objects' meshes (ids = object indices) and the room."""

    caster: RayCaster

    @classmethod
    def of(cls, result: SceneResult) -> SceneCaster:
        parts: list[tuple[trimesh.Trimesh | trimesh.Scene, np.ndarray, int]] = [
            (o.asset_mesh(), check_transform(o.T, o.name), k) for k, o in shown_objects(result)
        ]
        if result.background.mesh is not None:
            parts.append((result.background.mesh, np.eye(4), ROOM_ID))
        return cls(RayCaster(parts))

    def instance_map(self, height: int) -> np.ndarray:
        """(height, 2 height) int32 id of the surface seen by each pixel-centre ray, -1 for
        none; the rays of `render` (float32 directions of `ray_directions`), so the two agree."""
        d = ray_directions(EquirectCamera(np.eye(4), height)).reshape(-1, 3).astype(np.float32)
        hits = self.caster.intersect(np.zeros_like(d), d)  # the camera at the world origin
        ids = np.full(len(d), -1, np.int32)
        hit = hits.face >= 0
        ids[hit] = self.caster.scene.face_instance[hits.face[hit]]
        return ids.reshape(height, 2 * height)

    def render(self, height: int) -> np.ndarray:
        """(height, 2 height, 3) uint8 shaded panorama of the composed scene."""
        return self._shaded(height).rgb

    def views(self, height: int, shaded: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """`instance_map(height)` and, with `shaded`, `render(min(height, RENDER_HEIGHT))`:
        one ray cast for both where the heights agree (a panorama of at most RENDER_HEIGHT
        rows), since a render traces the same rays and keeps their ids."""
        render_height = min(height, RENDER_HEIGHT)
        if not shaded:
            return self.instance_map(height), None
        if render_height != height:
            return self.instance_map(height), self.render(render_height)
        both = self._shaded(height)
        return both.instance, both.rgb

    def _shaded(self, height: int) -> _Shaded:
        r = self.caster.render(EquirectCamera(np.eye(4), height), background=RENDER_BACKGROUND)
        return _Shaded(np.clip(np.round(r.rgb * 255.0), 0, 255).astype(np.uint8), r.instance)


@dataclass(frozen=True)
class _Shaded:
    rgb: np.ndarray
    instance: np.ndarray


def mask_iou(mask: np.ndarray, silhouette: np.ndarray) -> float:
    """IoU of two (H, W) bool masks (0 when both are empty)."""
    if mask.shape != silhouette.shape:
        raise Pano3DError(f"mask of shape {mask.shape} does not match the panorama's {silhouette.shape}")
    union = np.logical_or(mask, silhouette).sum()
    return float(np.logical_and(mask, silhouette).sum() / union) if union else 0.0


def _fit(image: np.ndarray, height: int, nearest: bool = False) -> np.ndarray:
    """image resized to at most `height` rows (2:1 kept)."""
    if image.shape[0] <= height:
        return image
    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(image, (2 * height, height), interpolation=interpolation)


def overlay_image(result: SceneResult, inputs: SceneInputs, instances: np.ndarray) -> np.ndarray:
    """The input panorama with every object's mask tinted and outlined (2 px) and its
    re-rendered silhouette outlined (1 px) in the object's palette colour.

    instances: the (H, 2H) instance map of `SceneCaster.instance_map` at the panorama's size.
    """
    height = min(inputs.panorama.height, OVERLAY_HEIGHT)
    masks_by_name = {i.name: i.mask for i in inputs.instances}
    colors = palette(len(result.objects))
    empty = np.zeros((height, 2 * height), bool)
    masks = [
        _fit(np.asarray(m, np.uint8), height, nearest=True) > 0
        if (m := masks_by_name.get(o.name)) is not None
        else empty
        for o in result.objects
    ]
    small = _fit(instances, height, nearest=True)
    silhouettes = [small == k for k in range(len(result.objects))]
    out = mask_overlay(_fit(inputs.panorama.rgb, height), masks, colors)
    return mask_overlay(out, silhouettes, colors, fill=0.0, thickness=1)


def topdown_image(result: SceneResult) -> np.ndarray:
    """Floor plan: the layout polygon (else the objects' extent), the placed objects'
    oriented boxes labelled with their instance names, and the camera at the origin."""
    colors = palette(len(result.objects))
    shown = shown_objects(result)
    boxes = [oriented_box_of_mesh(o.asset_mesh(), check_transform(o.T, o.name)) for _, o in shown]
    layout = result.background.layout
    if layout is not None and layout.polygon is not None:
        polygon = np.asarray(layout.polygon, dtype=np.float64)
    else:
        pts = np.concatenate([np.zeros((1, 2))] + [np.asarray(b.footprint().exterior.coords) for b in boxes])
        lo, hi = pts.min(axis=0) - EXTENT_MARGIN, pts.max(axis=0) + EXTENT_MARGIN
        polygon = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    drawn = [{"centre": np.asarray(b.centre), "extents": np.asarray(b.extents), "yaw": b.yaw} for b in boxes]
    return topdown(polygon, drawn, [o.name for _, o in shown], colors=[colors[k] for k, _ in shown])
