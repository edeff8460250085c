"""The pipeline's data model: what goes in, what each stage hands on, what comes out.

Frames and units follow docs/conventions.md: panoramas are H x 2H, world is Z-up
metres with the camera at the origin, object transforms T map the asset local frame
to the world, crop cameras are c2w pinholes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from pipeline.errors import Pano3DError
from pipeline.geometry.camera import PinholeCamera
from pipeline.geometry.gaussians import Gaussians


@dataclass
class Panorama:
    """The input panorama.

    rgb (H, 2H, 3) uint8, at full input resolution (never downsampled).
    depth (H, 2H) float32 ray length in metres, NaN where unknown; None without depth.
    name: the view name (scene folders: the panorama's file stem).
    source: where it came from (a path or "upload"), for messages.
    void (H, 2H) bool: pixels without image data (the constant caps some captures leave
    at the poles); stages that read pixels ignore them. None: every pixel is data.
    """

    rgb: np.ndarray
    name: str = "pano"
    depth: np.ndarray | None = None
    source: str = ""
    void: np.ndarray | None = None

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


@dataclass
class Instance:
    """One object to reconstruct: name (unique, e.g. "chair_1"), label ("chair"), its
    visible (H, 2H) bool mask in the panorama (None until the segment stage has run for
    box prompts), and the optional box prompt (x0, y0, x1, y1) in pixels of the panorama
    it was drawn on (x0 > x1 when it wraps across the seam). region: (H, 2H) bool, the box
    prompt's pixels in this panorama when they are not the box's: a box drawn on a tilted
    panorama, levelled with it (`pipeline.geometry.upright`; a box's outline through a
    rotation is no lon/lat box: near a pole its bounds span half the sphere); None: the
    box's own pixels."""

    name: str
    label: str
    mask: np.ndarray | None = None
    box: tuple[float, float, float, float] | None = None
    region: np.ndarray | None = None


@dataclass
class SceneInputs:
    """Everything a pipeline run starts from.

    camera_height: metres above the floor when known (input, gt); None to estimate.
    assets: per-instance user-supplied mesh files (the `upload` generator).
    gt: the synthetic scene's gt.json when the input is a synthetic scene folder
    (benchmarks only; no stage may read it unless a `gt` backend is selected).
    warnings: what input validation changed or skipped, in words for the user.
    skipped: instances dropped by validation, (name, reason).
    upright: the camera tilt found and whether the inputs were levelled
    (`pipeline.geometry.upright.upright_inputs`; transforms.json `upright`), None
    before that ran.
    generate_only: the instances the generate stage makes assets for (None: all); a
    multi-view run (`pipeline.multiview.compose`) generates each instance in one view.
    given_assets: candidates (best first) by instance name that another view's run
    generated; the runner gives them to the objects before the align stage.
    """

    panorama: Panorama
    instances: list[Instance]
    camera_height: float | None = None
    assets: dict[str, str] = field(default_factory=dict)
    gt: dict | None = None
    warnings: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    upright: dict | None = None
    generate_only: frozenset[str] | None = None
    given_assets: dict[str, list[Asset]] = field(default_factory=dict)


@dataclass
class CropView:
    """The preprocessing stage's views of one instance (paper section 3.2.1).

    lon_deg, lat_deg, fov_deg: the crop parameters (crop_for_mask).
    camera: the crop's PinholeCamera (c2w in the world).
    image (h, w, 3) uint8: the crop with everything outside the mask white (aligner input).
    mask (h, w) bool: the instance mask in the crop.
    rgba (h', w', 4) uint8 and rgba_camera: the object recentred to fill ~85 % of a
    square (generator input), with its own camera.
    depth (h, w) float32 z-depth in metres (NaN unknown), or None without depth.
    camera_height: metres of the panorama camera above the floor (the floor is world
    z = -camera_height) where the depth stage gave one with the depth; None otherwise.
    """

    lon_deg: float
    lat_deg: float
    fov_deg: float
    camera: PinholeCamera
    image: np.ndarray
    mask: np.ndarray
    rgba: np.ndarray
    rgba_camera: PinholeCamera
    depth: np.ndarray | None = None
    camera_height: float | None = None


@dataclass
class Asset:
    """A generated / retrieved object in the asset local frame (+Z up, centred, largest
    side 1, front -Y). source: "library:<id>", "upload:<file>", "<generator>:..." ."""

    source: str
    mesh: trimesh.Trimesh | None = None
    gaussians: Gaussians | None = None
    score: float = 0.0
    hints: dict[str, Any] = field(default_factory=dict)


@dataclass
class StageStep:
    """One entry of an object's placement history."""

    stage: str
    T: np.ndarray
    score: dict[str, float] = field(default_factory=dict)


@dataclass
class ObjectResult:
    """Where one instance ended up.

    status: "placed" or "failed" (with `error`, a sentence for the user).
    T (4, 4): local -> world of the final placement; None when failed.
    history: every stage's T and scores, in order. seconds: wall time per stage.
    support: what it stands on ("floor", "wall", another object's name; physics stage).
    warnings: what makes the placement doubtful, in words (export stage).
    """

    name: str
    label: str
    status: str = "pending"
    error: str | None = None
    asset: Asset | None = None
    T: np.ndarray | None = None
    history: list[StageStep] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    mask_iou: float | None = None
    support: str | None = None
    warnings: list[str] = field(default_factory=list)

    def asset_mesh(self) -> trimesh.Trimesh:
        """The asset's mesh (local frame); a Pano3DError, which fails this object in a
        per-object stage, when the generate stage produced none."""
        if self.asset is None or self.asset.mesh is None:
            raise Pano3DError("no asset mesh (the generate stage did not produce one)")
        return self.asset.mesh

    def world_T(self) -> np.ndarray:
        """T (4, 4), local -> world; a Pano3DError when no aligner placed the object."""
        if self.T is None:
            raise Pano3DError("not placed (the align stage did not place it)")
        return self.T

    def fail(self, stage: str, message: str) -> None:
        self.status = "failed"
        self.error = f"{stage}: {message}"

    def place(self, stage: str, T: np.ndarray, **scores: float) -> None:
        self.T = np.asarray(T, dtype=np.float64)
        self.status = "placed"
        self.error = None
        self.history.append(StageStep(stage, self.T.copy(), {k: float(v) for k, v in scores.items()}))


@dataclass
class Layout:
    """Room layout: camera height, ceiling height (above the floor), floor polygon
    (N, 2) world x-y metres counter-clockwise, and the backend that produced it."""

    camera_height: float
    ceiling_height: float | None = None
    polygon: np.ndarray | None = None
    source: str = ""


@dataclass
class Background:
    """The empty room: inpainted panorama (H, 2H, 3) uint8, its layout, background
    Gaussians (world frame) and a room mesh (world frame), each optional."""

    inpainted: np.ndarray | None = None
    layout: Layout | None = None
    gaussians: Gaussians | None = None
    mesh: trimesh.Trimesh | None = None


@dataclass
class SceneResult:
    """The pipeline's output: objects (placed and failed), background, camera height,
    wall seconds per stage, written files by name, warnings for the user, the
    camera tilt found in the panorama (`SceneInputs.upright`), and for a scene fused
    from several panoramas its views and their poses (`pipeline.multiview.compose.views_entry`;
    None for one panorama)."""

    objects: list[ObjectResult]
    background: Background
    camera_height: float
    seconds: dict[str, float] = field(default_factory=dict)
    outputs: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    upright: dict | None = None
    views: dict | None = None

    @property
    def placed(self) -> list[ObjectResult]:
        return [o for o in self.objects if o.status == "placed"]

    @property
    def failed(self) -> list[ObjectResult]:
        return [o for o in self.objects if o.status == "failed"]
