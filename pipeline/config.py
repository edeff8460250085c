"""The pipeline's configuration: one pydantic model, one section per stage.

Every field has a documented default that runs on a 2-core CPU without downloaded
weights. Backends are chosen by name (see ``pano3d info``); unknown keys are errors,
so a typo in a YAML file or a ``--set`` never passes silently.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeline.device import DEVICE_PATTERN
from pipeline.errors import Pano3DError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


#: Marks a setting that names a file or folder on the machine that runs the pipeline.
#: The command line may set it; a service job may not (api.options refuses it, the
#: worker takes it from the server's settings), since a client's path would make the
#: worker read or write wherever the client likes.
SERVER_PATH: dict[str, Any] = {"x-server-path": True}

# Bounds of the numeric settings: what any real room needs, with headroom, so that no
# config (a service job's options least of all) can ask for unbounded memory, disk or time.
#: Largest seed: numpy, torch and Python's random all take 0 .. 2**31 - 1.
MAX_SEED = 2**31 - 1
MAX_INSTANCES = 256
MAX_MASK_PIXELS_THRESHOLD = 1_000_000
#: Memory (peak, while sampling and writing) and disk (a row in scene.ply; twice that
#: with export.object_plys) per object Gaussian, measured on 1-3 objects of 1e6 Gaussians.
GAUSSIAN_MEMORY_BYTES = 560
GAUSSIAN_DISK_BYTES = 68
MAX_GAUSSIANS_PER_PIXEL = 64.0
MAX_OBJECT_GAUSSIANS = 1_000_000
MAX_SCENE_GAUSSIANS = 4_000_000


class InputConfig(_Section):
    min_mask_pixels: int = Field(
        64,
        ge=1,
        le=MAX_MASK_PIXELS_THRESHOLD,
        description="masks with fewer pixels are skipped (they stay background); at most "
        f"{MAX_MASK_PIXELS_THRESHOLD} (a 1000 x 1000 patch: a larger threshold "
        "would skip whole furniture)",
    )
    max_instances: int = Field(
        64,
        ge=1,
        le=MAX_INSTANCES,
        description="more instances than this is an error; at most "
        f"{MAX_INSTANCES} (a furnished room has tens; each instance costs a crop, "
        "a generation and an alignment)",
    )
    aspect_tolerance: float = Field(0.01, ge=0, le=0.1, description="relative deviation from 2:1 that is resampled")
    upright: bool = Field(
        True,
        description="estimate the camera's roll and pitch from the panorama's vertical "
        "lines and level the panorama, depth and masks before any stage",
    )


#: Segment backends that find the objects themselves when the inputs name none.
DETECTING_SEGMENTERS = ("grounded-sam",)
#: Longest list of extra detection labels, and longest label (characters).
MAX_LABELS, MAX_LABEL_CHARS = 64, 40


class SegmentConfig(_Section):
    backend: str = Field(
        "grabcut", description="box prompts -> masks; grounded-sam also finds the objects when no instance is given"
    )
    iterations: int = Field(5, ge=1, le=20, description="GrabCut iterations")
    labels: list[str] = Field(
        default_factory=list,
        max_length=MAX_LABELS,
        description="grounded-sam: labels to detect besides the size priors' labels (e.g. ['piano', 'aquarium'])",
    )
    tile_fov: float = Field(
        90.0, ge=45, le=120, description="grounded-sam: horizontal field of view of the detection tiles, degrees"
    )
    tile_overlap: float = Field(
        0.25, ge=0.1, le=0.6, description="grounded-sam: share of a tile's field of view its neighbours overlap"
    )
    tile_size: int = Field(800, ge=128, le=1536, description="grounded-sam: detection tile side, pixels")
    box_threshold: float = Field(0.35, gt=0, lt=1, description="grounded-sam: least detection score kept")
    nms_iou: float = Field(
        0.5, gt=0, lt=1, description="grounded-sam: spherical IoU above which two detections are one object"
    )

    @property
    def detects(self) -> bool:
        """Whether the backend finds the objects when the inputs give neither masks nor boxes."""
        return self.backend in DETECTING_SEGMENTERS

    @field_validator("labels")
    @classmethod
    def _labels(cls, v: list[str]) -> list[str]:
        out = [" ".join(label.lower().split()) for label in v]
        bad = [label for label in out if not label or len(label) > MAX_LABEL_CHARS or "." in label]
        if bad:
            raise ValueError(
                f"labels must be 1-{MAX_LABEL_CHARS} characters without '.', got {', '.join(map(repr, bad))}"
            )
        return out


class DepthConfig(_Section):
    backend: str = Field("auto", description="auto: given when the input has depth, else the CPU prior")
    tile_fov: float = Field(
        90.0, ge=45, le=120, description="depth-anything: horizontal field of view of the tiles, degrees"
    )
    tile_overlap: float = Field(
        0.25, ge=0.1, le=0.6, description="depth-anything: share of a tile's field of view its neighbours overlap"
    )
    tile_size: int = Field(518, ge=56, le=1036, description="depth-anything: tile side, pixels (a multiple of 14)")
    layout: bool = Field(
        True,
        description="floor-prior: estimate the room layout (camera height when not "
        "given, walls for wall-mounted objects, the room for physics)",
    )

    @field_validator("tile_size")
    @classmethod
    def _patches(cls, v: int) -> int:
        if v % 14:
            raise ValueError(f"tile_size must be a multiple of 14 (the model's patch), got {v}")
        return v


class CropConfig(_Section):
    size: int = Field(518, ge=64, le=2048, description="crop side in pixels")
    margin: float = Field(0.1, ge=0, le=1, description="extra field of view around the mask")
    fill: float = Field(0.85, gt=0.1, le=1.0, description="share of the generator crop the object fills")


class GenerateConfig(_Section):
    backend: str = Field("library", description="object generator: library, depth-lift, upload, library-label")
    top_k: int = Field(1, ge=1, le=10, description="candidates the aligner tries, keeping the best placement")
    candidates: int = Field(3, ge=1, le=10, description="candidates a generator returns (the library's top k)")
    library: str | None = Field(
        None,
        description="asset folder with catalogue.json (default: the shipped library); "
        "server setting PANO3D_ASSET_LIBRARY in the service",
        json_schema_extra=SERVER_PATH,
    )
    cache_dir: str | None = Field(
        None,
        description="template cache folder (default $PANO3D_CACHE or ~/.cache/pano3d); "
        "server setting PANO3D_CACHE in the service",
        json_schema_extra=SERVER_PATH,
    )
    context: bool = Field(
        True,
        description="library: order each object's candidates with the room type the "
        "other objects point to (docs/backends.md)",
    )
    room: str | None = Field(
        None, description="library: the room type, when known (e.g. kitchen); default: inferred from the objects"
    )
    lift_below: float = Field(
        0.2,
        ge=0,
        le=1,
        description="library: put a depth-lift first when the best score is below this and there is depth (0: never)",
    )
    lift_thickness: float = Field(
        0.5,
        gt=0,
        le=5,
        description="depth-lift: thickness as a share of the surface width when the label has no library prior",
    )
    upload_up: str = Field("+y", description="upload: up axis of OBJ/PLY/STL/OFF files (glTF is always +y)")
    upload_front: str | None = Field(None, description="upload: front axis of those files (default: +z for +y up)")

    @field_validator("room")
    @classmethod
    def _normalise_room(cls, v: str | None) -> str | None:
        from pipeline.generators.context import room_key

        return (room_key(v) or None) if v is not None else None

    @model_validator(mode="after")
    def _room_of_the_shipped_library(self) -> GenerateConfig:
        # Checked here for the shipped library, which every process has; another
        # library's room types are checked by the stage, on the machine that has it.
        if self.room is not None and self.library is None:
            from pipeline.assets import AssetLibrary
            from pipeline.generators.context import known_room

            known_room(AssetLibrary.default().room_types(), self.room)
        return self


class AlignConfig(_Section):
    backend: str = Field("render-compare", description="object-to-world aligner")
    upright: bool = Field(True, description="restrict rotations to yaw about world Z")
    resolution: int = Field(48, ge=16, le=512, description="side (pixels) of the view the aligners render and compare")
    samples: int = Field(1024, ge=64, le=65536, description="surface samples of the asset the soft renderer splats")
    yaws: int = Field(8, ge=1, le=72, description="render-compare: uniform yaw hypotheses (plus the generator's)")
    keep: int = Field(2, ge=1, le=16, description="render-compare: best hypotheses refined by Adam")
    iterations: int = Field(24, ge=1, le=500, description="render-compare: Adam steps on the kept hypotheses")
    opt_iterations: int = Field(40, ge=1, le=2000, description="opt: the baseline's fixed Adam budget")
    init: Literal["grid", "a-vggt"] = Field(
        "grid",
        description="render-compare: hypotheses from the uniform yaw grid (yaws), or a-vggt: also the A-VGGT "
        "prediction, the boxes at its yaw and the opposite one, and its translation and scale at every yaw",
    )
    avggt_weights: str | None = Field(
        None,
        description="a-vggt (backend or init): checkpoint (.safetensors) path (default the one shipped in "
        "models/avggt/weights, docs/avggt.md)",
        json_schema_extra=SERVER_PATH,
    )


class RefineConfig(_Section):
    backend: str = Field("render-compare-step", description="coarse-to-fine refinement (C2F)")
    max_steps: int = Field(5, ge=1, le=20, description="K_max")
    tau: float = Field(
        0.001,
        ge=0,
        le=1,
        description="stop when the Chamfer improvement (metres) is below tau; "
        "at most 1 (a metre: larger stops before any step)",
    )
    resolution: int = Field(64, ge=16, le=512, description="side (pixels) of the view the refiner renders")
    iterations: int = Field(4, ge=1, le=100, description="render-compare-step: gradient steps per C2F step")


class PhysicsConfig(_Section):
    backend: str = Field("contact", description="contact physics")
    max_move: float = Field(
        0.3, ge=0, le=10, description="largest correction per object, metres; at most 10 (a room's size)"
    )


class BackgroundConfig(_Section):
    backend: str = Field("classical", description="empty-room reconstruction")
    layout: Literal["estimate", "given", "box", "horizon"] = Field(
        "estimate",
        description="room layout: estimate (from the image), given (from the depth map), box (around "
        "the camera and objects), horizon (HorizonNet from $PANO3D_MODELS_DIR, docs/models.md; the "
        "estimate where its room is implausible)",
    )
    manhattan: bool = Field(True, description="walls at right angles; false fits any polygon")
    doorway: bool = Field(
        True,
        description="a camera standing in a doorway (a closet photographed from its opening) gets the small room "
        "it looks into, not that room and the one behind the camera together (docs/background.md)",
    )
    inpaint: Literal["structured", "opencv", "lama"] = Field(
        "structured",
        description="object removal: structured (each room surface filled from itself), opencv, lama (Big-LaMa "
        "from $PANO3D_MODELS_DIR, docs/models.md)",
    )
    inpaint_method: Literal["telea", "ns"] = Field("telea", description="OpenCV method of inpaint=opencv")
    working_height: int = Field(256, ge=64, le=1024, description="panorama height for layout and inpainting")
    gaussian_height: int = Field(
        512,
        ge=32,
        le=2048,
        description="background Gaussians: as many as the equator pixels of a panorama this tall (capped by the input)",
    )
    merge_levels: int = Field(
        1,
        ge=0,
        le=3,
        description="flat background regions (one surface, one colour) get one Gaussian per 4^k directions, k up "
        "to this (0: one per direction everywhere; 1: 0.47-0.56 of the Gaussians on the rooms of "
        "docs/benchmarks.md, issue 23, their panoramas re-rendered 40-46 dB from those of 0)",
    )
    merge_tolerance: float = Field(
        0.06,
        ge=0,
        le=1,
        description="largest colour range (0-1, any channel) of the panorama pixels a merged Gaussian covers",
    )
    mask_dilation: float = Field(
        0.006, ge=0, le=0.05, description="object masks grow by this share of the panorama height before inpainting"
    )
    room_mesh: bool = Field(True, description="add the textured room mesh to scene.glb")


class ExportConfig(_Section):
    ply_axes: Literal["y-up", "z-up", "y-down"] = Field(
        "y-up", description="axes of PLY files: y-up (glTF, overlays the GLB), z-up (world), y-down (3DGS/SuperSplat)"
    )
    object_gaussians_per_pixel: float = Field(
        1.0,
        gt=0,
        le=MAX_GAUSSIANS_PER_PIXEL,
        description="Gaussians sampled on an object mesh per pixel its surface covers in the input panorama, seen "
        "head-on from the camera at its distance (1: the panorama's own detail, which is all it can show; "
        "the former 40000 per m^2 was 3-14 per pixel at 1.5-3 m on a 512-row panorama); "
        f"at most {MAX_GAUSSIANS_PER_PIXEL:.0f}",
    )
    object_plys: bool = Field(
        False, description="also write objects/<instance>.ply, each object's Gaussians alone (scene.ply has them all)"
    )
    max_object_gaussians: int = Field(
        200_000,
        ge=100,
        le=MAX_OBJECT_GAUSSIANS,
        description=f"cap per object; at most {MAX_OBJECT_GAUSSIANS} (a dense 3DGS capture of one piece of "
        f"furniture; each Gaussian costs about {GAUSSIAN_MEMORY_BYTES} B of memory while exporting and "
        f"{GAUSSIAN_DISK_BYTES} B on disk in scene.ply)",
    )
    max_scene_gaussians: int = Field(
        2_000_000,
        ge=100,
        le=MAX_SCENE_GAUSSIANS,
        description="cap on the object Gaussians of the whole scene: when the objects' own counts add up to more, "
        f"every object is thinned by the same factor; at most {MAX_SCENE_GAUSSIANS} (about "
        f"{MAX_SCENE_GAUSSIANS * GAUSSIAN_MEMORY_BYTES / 2**30:.1f} GiB of memory and "
        f"{MAX_SCENE_GAUSSIANS * GAUSSIAN_DISK_BYTES / 2**20:.0f} MiB of files, the worst case of a job)",
    )
    previews: bool = Field(True, description="write preview/*.png")


class RegistrationConfig(_Section):
    """Relative pose of two panoramas of one room from their images (pipeline.multiview.register)."""

    tile_fov: float = Field(80.0, ge=60.0, le=120.0, description="field of view (deg) of the feature tiles")
    oversample: float = Field(2.0, ge=0.5, le=3.0, description="tile pixels per panorama pixel at a tile's centre")
    max_features_per_tile: int = Field(3000, ge=50, le=20000, description="strongest SIFT keypoints kept per tile")
    contrast: float = Field(0.005, gt=0.0, le=0.1, description="SIFT contrast threshold (OpenCV's default 0.04)")
    ratio: float = Field(0.8, gt=0.0, lt=1.0, description="Lowe's ratio test of the descriptor matches")
    threshold_px: float = Field(
        1.0, gt=0.0, le=10.0, description="RANSAC inlier bound on the epipolar distance, panorama pixels"
    )
    iterations: int = Field(2000, ge=10, le=100000, description="most RANSAC samples per model")
    min_inliers: int = Field(40, ge=8, le=10000, description="fewer upright inliers than this refuses the pair")
    min_floor_points: int = Field(
        12,
        ge=3,
        le=10000,
        description="fewer floor points agreeing on the metric scale (and a weak sweep) refuses the pair",
    )
    min_sweep_correlation: float = Field(
        0.1, gt=0.0, lt=1.0, description="the floor sweep sets the scale when its correlation reaches this"
    )


class TextConfig(_Section):
    backend: Literal["procedural", "diffusion"] = Field(
        "procedural",
        description="text-to-scene: procedural (a rendered room with the prompt's objects, CPU), diffusion (a "
        "panorama from the text-to-image model in $PANO3D_MODELS_DIR, its objects found by a detecting "
        "segment.backend; docs/models.md)",
    )
    steps: int = Field(30, ge=1, le=200, description="denoising steps of text.backend=diffusion")
    guidance: float = Field(7.5, ge=0, le=30, description="classifier-free guidance scale of text.backend=diffusion")


class PipelineConfig(_Section):
    device: str = Field(
        "auto",
        pattern=DEVICE_PATTERN,
        description="torch device of every torch code path (renderer, aligners, fits, learned models): "
        "auto (the first GPU when torch sees one, else the CPU), cpu, cuda or cuda:N; "
        "CUDA where there is none is an error before any stage runs (pipeline.device)",
    )
    camera_height: float | None = Field(None, gt=0.3, lt=5.0, description="metres; None: input, estimate or 1.6")
    default_camera_height: float = Field(1.6, gt=0.3, lt=5.0, description="used when nothing else gives one")
    seed: int = Field(
        0,
        ge=0,
        le=MAX_SEED,
        description="seed of every random choice, for reproducible runs; "
        f"0 to {MAX_SEED} (what every random generator takes)",
    )
    inputs: InputConfig = InputConfig()
    text: TextConfig = TextConfig()
    segment: SegmentConfig = SegmentConfig()
    depth: DepthConfig = DepthConfig()
    crops: CropConfig = CropConfig()
    generate: GenerateConfig = GenerateConfig()
    align: AlignConfig = AlignConfig()
    refine: RefineConfig = RefineConfig()
    physics: PhysicsConfig = PhysicsConfig()
    background: BackgroundConfig = BackgroundConfig()
    export: ExportConfig = ExportConfig()
    registration: RegistrationConfig = RegistrationConfig()

    @model_validator(mode="after")
    def _diffusion_needs_a_detector(self) -> PipelineConfig:
        # A generated panorama comes without masks or boxes: only a detecting segmenter finds its objects.
        if self.text.backend == "diffusion" and not self.segment.detects:
            raise ValueError(
                "text.backend=diffusion makes a panorama without masks or boxes, so segment.backend must find "
                f"the objects: set segment.backend to {' or '.join(DETECTING_SEGMENTERS)} "
                f"(not {self.segment.backend!r})"
            )
        return self

    def section(self, stage: str) -> dict:
        """The config that affects one stage, for checkpoint fingerprints."""
        part = getattr(self, stage, None)
        base = {
            "seed": self.seed,
            "camera_height": self.camera_height,
            "default_camera_height": self.default_camera_height,
        }
        return base | (part.model_dump() if isinstance(part, BaseModel) else {})


def server_path_keys(
    data: dict[str, Any] | None, model: type[BaseModel] = PipelineConfig, prefix: str = ""
) -> list[str]:
    """Dotted keys of `data` (a config mapping, as a job's options) that set a SERVER_PATH field."""
    found: list[str] = []
    for key, value in (data or {}).items():
        info = model.model_fields.get(key) if isinstance(key, str) else None
        if info is None:
            continue  # unknown keys are the validator's to report
        if isinstance(info.json_schema_extra, dict) and info.json_schema_extra.get("x-server-path"):
            found.append(prefix + key)
        elif isinstance(value, dict) and isinstance(info.annotation, type) and issubclass(info.annotation, BaseModel):
            found += server_path_keys(value, info.annotation, f"{prefix}{key}.")
    return found


def _explain(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "config"
        parts.append(f"{where}: {err['msg']}")
    return "; ".join(parts)


def config_from_dict(data: dict[str, Any] | None) -> PipelineConfig:
    try:
        return PipelineConfig.model_validate(data or {})
    except ValidationError as exc:
        raise Pano3DError(f"invalid pipeline config: {_explain(exc)}") from None


def parse_override(text: str) -> tuple[list[str], Any]:
    """ "align.backend=opt" -> (["align", "backend"], "opt"); values are parsed as YAML."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise Pano3DError(f"--set expects key=value (e.g. align.backend=icp), got {text!r}")
    return key.strip().split("."), yaml.safe_load(value) if value.strip() else None


def load_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> PipelineConfig:
    """YAML file (optional) then `--set key=value` overrides, validated together."""
    data: dict[str, Any] = {}
    if path is not None:
        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
        except FileNotFoundError:
            raise Pano3DError(f"config file {path} does not exist") from None
        except yaml.YAMLError as exc:
            raise Pano3DError(f"config file {path} is not valid YAML: {exc}") from None
        if not isinstance(data, dict):
            raise Pano3DError(f"config file {path} must hold a mapping of sections, got {type(data).__name__}")
    for text in overrides:
        keys, value = parse_override(text)
        node = data
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise Pano3DError(f"--set {text}: {k} is not a section")
        node[keys[-1]] = value
    return config_from_dict(data)
