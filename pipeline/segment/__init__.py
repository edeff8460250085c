"""Segmentation algorithms behind the segment stage (`pipeline.stages.segment`):
`grabcut`, box prompts to masks with OpenCV GrabCut on perspective crops."""
