"""Learned room layout: HorizonNet re-implemented to load its published checkpoints
(`background.layout=horizon`, docs/models.md). Weights are read from
`$PANO3D_MODELS_DIR`, never downloaded."""
