"""Learned generators for GPU workers (docs/models.md): Big-LaMa inpainting
(`background.inpaint=lama`), panorama text-to-image through diffusers
(`text.backend=diffusion`) and image-to-3D adapters (`generate.backend=trellis`,
`hunyuan3d`). Each imports its library lazily and loads weights from
`$PANO3D_MODELS_DIR`, never downloading them.
"""
