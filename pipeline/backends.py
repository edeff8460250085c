"""Registration of the built-in backends of every stage (see ``pipeline.registry``).

Each entry names its factory as "module:attribute" so that importing this file loads
nothing heavy. Later modules add their backends here, one block per stage.
"""

from pipeline.registry import Backend, register, requires_modules

register(Backend(
    stage="crops",
    name="perspective",
    description="distortion-free pinhole crops straight from the full-resolution panorama (OpenCV remap, seam-safe)",
    factory="pipeline.stages.crops:run",
    probe=requires_modules("cv2", "numpy"),
))

# --- depth -------------------------------------------------------------------------
register(Backend("depth", "auto", "the input's depth when given, else none", "pipeline.stages.depth:auto"))
register(Backend("depth", "given", "the input depth file (ray length)", "pipeline.stages.depth:given"))
register(Backend("depth", "none", "no depth", "pipeline.stages.depth:none"))

# --- generate ----------------------------------------------------------------------
register(Backend("generate", "library-label", "the library asset whose label or synonym matches the instance label",
                 "pipeline.stages.generate:library_label"))

# --- align -------------------------------------------------------------------------
register(Backend("align", "icp", "the paper's ICP baseline: normalised point-to-point ICP on crop depth (small_gicp)",
                 "pipeline.stages.align_icp:icp", probe=requires_modules("small_gicp")))

# --- refine, physics, background: pass-through defaults ------------------------------
for _stage in ("refine", "physics", "background"):
    register(Backend(_stage, "none", "leave the scene as it is", "pipeline.stages.passthrough:none"))

# --- compose, export -----------------------------------------------------------------
register(Backend("compose", "default", "gather objects and background into the scene result",
                 "pipeline.stages.compose:run"))
register(Backend("export", "files", "scene.glb, objects/*.glb|ply, scene.ply, transforms.json, previews",
                 "pipeline.stages.export:files"))

# --- segment -------------------------------------------------------------------------
register(Backend("segment", "grabcut", "box prompts -> masks: OpenCV GrabCut on a perspective crop around each box "
                 "(seam-safe); masks given as input pass through", "pipeline.stages.segment:run",
                 probe=requires_modules("cv2")))

# --- render --------------------------------------------------------------------------
register(Backend("render", "raycast", "mesh ray caster on Embree: pinhole and equirectangular RGB, albedo, depth, "
                 "instance ids, normals, alpha; reference views", "pipeline.render.raycast:render_mesh",
                 probe=requires_modules("embreex", "trimesh")))
register(Backend("render", "soft", "differentiable soft renderer (torch): splatted surface samples -> silhouette, "
                 "depth, colour with pose gradients", "pipeline.render.soft:soft_render", probe=requires_modules("torch")))
register(Backend("render", "gaussians", "tile-based CPU Gaussian rasterizer (EWA, SH 0-3), pinhole and "
                 "equirectangular", "pipeline.render.splat:render_gaussians", probe=requires_modules("torch")))
