"""Registration of the built-in backends of every stage (see ``pipeline.registry``).

Each entry names its factory as "module:attribute" so that importing this file loads
nothing heavy. Later modules add their backends here, one block per stage.
"""

import os
from pathlib import Path

from pipeline.registry import Availability, Backend, ModelWeights, register

# --- published models (docs/models.md): folders under $PANO3D_MODELS_DIR ---------------
GROUNDING_DINO = ModelWeights(
    "grounding-dino-tiny",
    "IDEA-Research/grounding-dino-tiny",
    "Apache-2.0",
    check="models.perception.backend:check_detector",
)
SAM = ModelWeights("sam-vit-base", "facebook/sam-vit-base", "Apache-2.0", check="models.perception.backend:check_sam")
DEPTH_ANYTHING = ModelWeights(
    "depth-anything-v2-metric-indoor-small",
    "depth-anything/Depth-Anything-V2-Metric-Indoor-Small-hf",
    "Apache-2.0",
    check="models.perception.depth:check",
)
BIG_LAMA = ModelWeights(
    "big-lama",
    "https://github.com/enesmsahin/simple-lama-inpainting/releases/download/v0.1.0/big-lama.pt",
    "Apache-2.0",
    check="models.generation.lama:check",
    # TorchScript, or the LaMa repository's Lightning checkpoint (big-lama.zip, with config.yaml)
    files=("big-lama.pt", "models/best.ckpt"),
)
PANORAMA_DIFFUSION = ModelWeights(
    "sd-t2i-360panoimage/sd-base",
    "archerfmy0831/sd-t2i-360panoimage",
    "CreativeML OpenRAIL-M (Stable Diffusion base; card: Apache-2.0)",
    check="models.generation.diffusion:check",
    subfolder="sd-base",
)
TRELLIS_IMAGE_LARGE = ModelWeights("trellis-image-large", "microsoft/TRELLIS-image-large", "MIT")
AMODAL3R = ModelWeights(
    "amodal3r",
    "Sm0kyWu/Amodal3R",
    "CC-BY-4.0 (Hugging Face card; the GitHub repository has no licence file)",
)
#: HorizonNet trained on MatterportLayout (the release's general-room model); the Google
#: Drive link is the one the release's README_MP3D.md gives for resnet50_rnn__mp3d.pth.
HORIZONNET = ModelWeights(
    "horizonnet/resnet50_rnn__mp3d.pth",
    "https://drive.google.com/open?id=1uEEhPVw6VbjwW3lO4btb8zExV8NqojTB",
    "MIT",
    check="models.layout.loading:check",
)
#: The function of `background.inpaint=lama` (`models.generation.lama.inpaint_lama`).
LAMA_INPAINT = "models.generation.lama:inpaint_lama"
#: The function of `background.layout=horizon` (`models.layout.backend.horizon_layout`).
HORIZON_LAYOUT = "models.layout.backend:horizon_layout"
#: The A-VGGT checkpoint trained here and shipped with the models package (relative to
#: it; docs/avggt.md): the default of `align.avggt_weights`.
AVGGT_SHIPPED = "avggt/weights/model.safetensors"
#: One object's A-VGGT transform, for `align.init=a-vggt` (`models.avggt.backend.predict_transform`).
AVGGT_PREDICT = "models.avggt.backend:predict_transform"
#: What a checkpoint is, from its card (`models.avggt.backend.describe`), for `pano3d info`.
AVGGT_DESCRIBE = "models.avggt.backend:describe"

_HUNYUAN_LICENCE = "Tencent Hunyuan 3D 2.0 Community License (not licensed in the EU, UK and South Korea)"
HUNYUAN3D = ModelWeights(
    "hunyuan3d-2/hunyuan3d-dit-v2-0", "tencent/Hunyuan3D-2", _HUNYUAN_LICENCE, subfolder="hunyuan3d-dit-v2-0"
)
#: Hunyuan3D-2's texture stage (multiview paint and delighting models, diffusers folders).
HUNYUAN3D_PAINT = ModelWeights(
    "hunyuan3d-2/hunyuan3d-paint-v2-0",
    "tencent/Hunyuan3D-2",
    _HUNYUAN_LICENCE,
    subfolder="hunyuan3d-paint-v2-0",
    files=("model_index.json",),
)
HUNYUAN3D_DELIGHT = ModelWeights(
    "hunyuan3d-2/hunyuan3d-delight-v2-0",
    "tencent/Hunyuan3D-2",
    _HUNYUAN_LICENCE,
    subfolder="hunyuan3d-delight-v2-0",
    files=("model_index.json",),
)


def dinov2_in_torch_hub() -> Availability:
    """TRELLIS and Amodal3R load their image encoder (DINOv2 ViT-L/14 with registers)
    through torch.hub when they load; nothing is downloaded at run time, so the hub cache
    must hold it (model_apis.md 1.3)."""
    home = os.environ.get("TORCH_HOME") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torch"
    hub = Path(home) / "hub"
    needed = [
        hub / "facebookresearch_dinov2_main" / "hubconf.py",
        hub / "checkpoints" / "dinov2_vitl14_reg4_pretrain.pth",
    ]
    missing = [str(p) for p in needed if not p.is_file()]
    if missing:
        return Availability(
            False,
            f"missing DINOv2 in the torch hub cache: {', '.join(missing)}; on a machine with internet run "
            "`python -c \"import torch; torch.hub.load('facebookresearch/dinov2', 'dinov2_vitl14_reg')\"` "
            f"and copy its {hub} here (or set TORCH_HOME)",
        )
    return Availability(True)


#: Weights of the `text.backend` values (text-to-scene makes the inputs: it is no stage).
TEXT_WEIGHTS: tuple[tuple[str, ModelWeights], ...] = (("diffusion", PANORAMA_DIFFUSION),)

register(
    Backend(
        stage="crops",
        name="perspective",
        description="distortion-free pinhole crops straight from the full-resolution panorama "
        "(OpenCV remap, seam-safe)",
        factory="pipeline.stages.crops:run",
        modules=("cv2", "numpy"),
    )
)

# --- depth -------------------------------------------------------------------------
register(Backend("depth", "auto", "the input's depth when given, else floor-prior", "pipeline.stages.depth:auto"))
register(Backend("depth", "given", "the input depth file (ray length)", "pipeline.stages.depth:given"))
register(Backend("depth", "none", "no depth", "pipeline.stages.depth:none"))

register(
    Backend(
        "depth",
        "depth-anything",
        "learned metric depth: Depth Anything on perspective tiles covering the sphere, z-depth to ray length, "
        "per-tile scales fitted on the overlaps, blended without seams (models/perception, docs/models.md)",
        "models.perception.depth:run",
        device="any",
        modules=("torch", "transformers"),
        weights=(DEPTH_ANYTHING,),
    )
)

# --- generate ----------------------------------------------------------------------
register(
    Backend(
        "generate",
        "library-label",
        "the library asset whose label or synonym matches the instance label",
        "pipeline.stages.generate:library_label",
    )
)
register(
    Backend(
        "generate",
        "library",
        "library assets ranked by appearance against the crop (label matches "
        "first), ordered with the room the other objects point to; depth-lift fallback below "
        "generate.lift_below",
        "pipeline.stages.generate:library",
        modules=("embreex", "scipy"),
    )
)
register(
    Backend(
        "generate",
        "depth-lift",
        "the crop's depth lifted to a closed, coloured mesh (needs depth)",
        "pipeline.stages.generate:depth_lift",
    )
)
register(
    Backend(
        "generate",
        "upload",
        "the user's mesh per instance (GLB/OBJ/PLY), library for the rest",
        "pipeline.stages.generate:upload",
    )
)

register(
    Backend(
        "generate",
        "trellis",
        "learned: TRELLIS-image-large on each crop's RGBA (mesh + Gaussians, unit cube, Z up, any yaw), "
        "cached per crop and seed, the library ranked behind it and standing in where it fails "
        "(models/generation/image_to_3d.py, docs/models.md)",
        "models.generation.image_to_3d:trellis",
        probe=dinov2_in_torch_hub,
        device="cuda",
        modules=("trellis", "spconv", "embreex", "scipy"),
        weights=(TRELLIS_IMAGE_LARGE,),
    )
)
register(
    Backend(
        "generate",
        "amodal3r",
        "learned: Amodal3R (TRELLIS fork for occluded objects) on each crop's RGB with its visibility mask "
        "(the objects in front marked occluded), mesh + Gaussians as TRELLIS; cached per crop, mask and seed, "
        "the library ranked behind it and standing in where it fails (models/generation/image_to_3d.py)",
        "models.generation.image_to_3d:amodal3r",
        probe=dinov2_in_torch_hub,
        device="cuda",
        modules=("amodal3r", "spconv", "embreex", "scipy"),
        weights=(AMODAL3R,),
    )
)
register(
    Backend(
        "generate",
        "hunyuan3d",
        "learned: Hunyuan3D-2 shape (hy3dgen) on each crop's RGBA, textured by hy3dgen.texgen where it runs, "
        "cached per crop and seed, the library ranked behind it and standing in where it fails "
        "(models/generation/image_to_3d.py, docs/models.md)",
        "models.generation.image_to_3d:hunyuan3d",
        device="cuda",
        modules=("hy3dgen", "embreex", "scipy"),
        weights=(HUNYUAN3D,),
        optional_weights=(HUNYUAN3D_PAINT, HUNYUAN3D_DELIGHT),
    )
)

# --- align -------------------------------------------------------------------------
register(
    Backend(
        "align",
        "icp",
        "the paper's ICP baseline: normalised point-to-point ICP on crop depth (small_gicp)",
        "pipeline.stages.align:icp",
        modules=("small_gicp",),
    )
)

# --- refine, physics, background: pass-through defaults ------------------------------
for _stage in ("refine", "physics", "background"):
    register(Backend(_stage, "none", "leave the scene as it is", "pipeline.stages.passthrough:none"))

# --- compose, export -----------------------------------------------------------------
register(
    Backend("compose", "default", "gather objects and background into the scene result", "pipeline.stages.compose:run")
)
register(
    Backend(
        "export",
        "files",
        "scene.glb, objects/*.glb|ply, scene.ply, transforms.json, previews",
        "pipeline.stages.export:files",
    )
)

# --- segment -------------------------------------------------------------------------
register(
    Backend(
        "segment",
        "grabcut",
        "box prompts -> masks: OpenCV GrabCut on a perspective crop around each box "
        "(seam-safe); masks given as input pass through",
        "pipeline.stages.segment:run",
        modules=("cv2",),
    )
)

register(
    Backend(
        "segment",
        "grounded-sam",
        "learned: Grounding DINO finds the objects on perspective tiles covering the sphere (prompted by "
        "the size priors' labels and segment.labels) when no instance is given, SAM masks them and every "
        "box prompt; masks given as input pass through (models/perception, docs/models.md)",
        "models.perception.backend:run",
        device="any",
        modules=("torch", "transformers"),
        weights=(GROUNDING_DINO, SAM),
    )
)

# --- alignment (issue 7): depth sources, oracle generator, aligners, C2F, physics -----
register(
    Backend(
        "depth",
        "gt",
        "the synthetic scene's ground-truth depth (benchmarks only: needs gt.json)",
        "pipeline.stages.depth:gt",
    )
)
register(
    Backend(
        "generate",
        "oracle",
        "benchmarks only, reads gt.json: the ground-truth asset with a seeded "
        "quarter turn and a 0.8-1.25 per-axis stretch (a generator's errors)",
        "pipeline.stages.oracle:oracle",
    )
)
register(
    Backend(
        "generate",
        "library-loo",
        "benchmarks only, reads gt.json: the library generator with each "
        "instance's ground-truth asset left out (shape discrepancy, like a real generator)",
        "pipeline.stages.oracle:library_loo",
        modules=("embreex", "scipy"),
    )
)
register(
    Backend(
        "align",
        "render-compare",
        "multi-hypothesis render-and-compare: yaw x box hypotheses scored in "
        "one batched soft-render pass, the best refined by Adam; with or without depth",
        "pipeline.stages.align:render_compare",
        modules=("torch",),
    )
)
register(
    Backend(
        "depth",
        "floor-prior",
        "no depth: per-object floor contacts (h / tan(-lat)), hidden contacts, "
        "supports and size priors from the masks, with a sparse pseudo point cloud",
        "pipeline.stages.depth:floor_prior",
    )
)
register(
    Backend(
        "refine",
        "render-compare-step",
        "coarse-to-fine (paper section 4): rigid updates from a few "
        "gradient steps of the render-compare objective, kept while the Chamfer to the pseudo cloud improves",
        "pipeline.stages.refine:render_compare_step",
        modules=("torch",),
    )
)


def _shipped_avggt() -> str:
    """The A-VGGT checkpoint shipped in the models package (models/avggt/weights), found
    without importing that package; "" where the model packages are not installed."""
    import importlib.util

    spec = importlib.util.find_spec("models")
    folders = list(spec.submodule_search_locations or []) if spec is not None else []
    return str(Path(folders[0]) / AVGGT_SHIPPED) if folders else ""


def _avggt_checkpoint() -> Availability:
    """Which checkpoint `align.backend=a-vggt` / `align.init=a-vggt` load by default, from
    its model card (`pano3d info` prints it); the packages and the file are checked first."""
    from pipeline.registry import import_attr

    describe = import_attr(AVGGT_DESCRIBE)
    return Availability(True, describe(Path(_shipped_avggt())))


register(
    Backend(
        "align",
        "a-vggt",
        "Alignment-VGGT (paper 3.2): T from one forward pass of the learned predictor (models/avggt, docs/avggt.md)",
        "models.avggt.backend:align",
        probe=_avggt_checkpoint,
        device="any",
        modules=("torch", "safetensors", "models"),
        weights=tuple(p for p in [_shipped_avggt()] if p),
    )
)
register(
    Backend(
        "align",
        "opt",
        "the paper's OPT baseline (REPARO-style): Adam on R, t, S from a naive start, "
        "mask + one-way Chamfer + photometric loss, fixed budget",
        "pipeline.stages.align:opt",
        modules=("torch",),
    )
)
register(
    Backend(
        "physics",
        "contact",
        "set objects within 10 cm of the floor on it, separate interpenetrating "
        "boxes with minimal order-independent moves (bounded), keep them inside the room layout",
        "pipeline.stages.physics:contact",
        modules=("shapely",),
    )
)

# --- background ----------------------------------------------------------------------
register(
    Backend(
        "background",
        "classical",
        "empty room on the CPU: seam-aware inpainting (OpenCV / per-surface "
        "fill), room layout from floor and ceiling boundaries (or HorizonNet: layout=horizon), background "
        "Gaussians on a Fibonacci sphere, textured room mesh",
        "pipeline.stages.background:classical",
        modules=("cv2", "scipy", "shapely"),
        option_weights=(("inpaint=lama", BIG_LAMA), ("layout=horizon", HORIZONNET)),
    )
)
