"""Learned perception through `transformers`: open-vocabulary detection (Grounding DINO)
and box-prompted segmentation (SAM) on perspective tiles of the panorama (docs/models.md).

Weights are read from folders under `$PANO3D_MODELS_DIR`, never downloaded.
"""
