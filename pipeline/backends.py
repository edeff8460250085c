"""Registration of the built-in backends of every stage (see ``pipeline.registry``).

Each entry names its factory as "module:attribute" so that importing this file loads
nothing heavy. Later modules add their backends here, one block per stage.
"""

from pipeline.registry import Backend, register, requires_modules

register(Backend(
    stage="crops",
    name="perspective",
    description="distortion-free pinhole crops straight from the full-resolution panorama (OpenCV remap, seam-safe)",
    factory="pipeline.geometry.crop:perspective_crop",
    probe=requires_modules("cv2", "numpy"),
))
