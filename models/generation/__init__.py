"""Learned generators for GPU workers (docs/models.md): Big-LaMa inpainting
(`background.inpaint=lama`), imported lazily and loading weights from `$PANO3D_MODELS_DIR`,
never downloading them.
"""
