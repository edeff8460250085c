"""Alignment-VGGT (paper section 3.2): a VGGT-style network that predicts an object's
transform from its panorama crop and the reference renders of its generated asset.

Modules: `config` (sizes, presets), `layers` / `patch_embed` / `aggregator` / `heads` /
`model` (the network), `pose_encoding` and `decode` (poses <-> T), `loading`
(build, strict safetensors checkpoints, VGGT-1B initialisation). See docs/avggt.md.
"""
