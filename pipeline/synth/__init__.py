"""Synthetic ground truth: furnished rooms from real CC0 furniture, rendered as panoramas
with exact masks, depth and object poses; and the procedural text-to-scene backend."""
