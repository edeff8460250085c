"""Inputs: panoramas, depth, scene folders and instance masks in every supported format,
validated into `pipeline.scene.SceneInputs` with errors that say what to fix."""

from pipeline.io.boxes import box_region, instances_from_boxes, load_boxes, mask_box
from pipeline.io.coco import instances_from_coco, load_coco
from pipeline.io.depth import load_depth
from pipeline.io.label_map import instances_from_label_map, load_labels_json, read_label_map
from pipeline.io.load import load_inputs, load_scene_folder
from pipeline.io.masks import read_mask, read_mask_folder
from pipeline.io.panorama import load_panorama, read_panorama
from pipeline.io.rle import decode_rle, encode_rle
from pipeline.io.scene_folder import SceneFolder, scan_scene_folder
from pipeline.io.validate import validate_instances

__all__ = [
    "box_region",
    "instances_from_boxes",
    "load_boxes",
    "mask_box",
    "instances_from_coco",
    "load_coco",
    "load_depth",
    "instances_from_label_map",
    "load_labels_json",
    "read_label_map",
    "load_inputs",
    "load_scene_folder",
    "read_mask",
    "read_mask_folder",
    "load_panorama",
    "read_panorama",
    "decode_rle",
    "encode_rle",
    "SceneFolder",
    "scan_scene_folder",
    "validate_instances",
]
