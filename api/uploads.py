"""Checking a `POST /v1/jobs` form before anything is stored or queued.

Every file is identified by its bytes (magic numbers), never by its name or declared
content type, and gets a server-chosen name in the job's input area; only mask file
names are kept, as instance names, after checking them against the scene-folder rule.
Images are checked from their headers (api.images): format, pixel cap, completeness
and the 2:1 shape of panoramas and masks (masks may be the panorama's size or the
same shape scaled, as the pipeline resizes them). Each mask must have an inside pixel
(seen while its completeness is checked, or else decoded to see it), and masks are
counted against the job's `inputs.max_instances`; depth maps are read and checked as
the pipeline reads them (pipeline.io.depth); JSON fields may hold only finite numbers.
Scene zips are checked for unsafe members, their bounds while they inflate
(worker.scenezip), masks, and the same image checks on the panoramas, masks and depth
maps inside. A panorama (or scene zip) without any instances
is refused unless the job's segment backend finds the objects itself and can run here
(`automatic_segmenter`).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from dataclasses import dataclass, field
from typing import IO, Any

from starlette.datastructures import FormData, UploadFile

from api.errors import ApiError
from api.images import (
    PANORAMA_FORMATS,
    DepthError,
    check_two_to_one,
    depth_shape,
    image_info,
    label_ids,
    mask_has_inside,
)
from api.options import checked_config
from pipeline.config import PipelineConfig
from service.settings import Settings
from worker.inputs import MASK_NAME
from worker.scenezip import SceneZipError, ZipLimits, check_scene_zip

#: Form fields and whether they may repeat.
FIELDS = {
    "panorama": True,  # repeated: one per view of a room (issue 24), with boxes keyed by view
    "masks": True,
    "label_map": False,
    "labels": False,
    "coco": False,
    "boxes": False,
    "depth": False,
    "poses": False,  # with several panoramas: {view: 4x4 camera-to-world}
    "scene": False,
    "options": False,
}
JSON_FIELDS = ("labels", "coco", "boxes", "poses")
MASK_SOURCES = ("masks", "label_map", "coco", "boxes")
_PANORAMA_RULE = "a panorama must be equirectangular, 2:1"
_MASK_RULE = "a mask must cover the whole 2:1 panorama, at its size or the same shape scaled"


@dataclass
class Part:
    slot: str
    filename: str | None
    stored_as: str
    data: IO[bytes]
    size: int
    sha256: str


@dataclass
class SceneUpload:
    parts: list[Part]
    queue: str
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def fingerprint(self) -> str:
        """Same fields, files and options -> same fingerprint (mask order does not matter;
        with several panoramas their file names, the view names, count too)."""
        h = hashlib.sha256()
        named = ("masks", "panorama") if sum(p.slot == "panorama" for p in self.parts) > 1 else ("masks",)
        for p in sorted(self.parts, key=lambda p: (p.slot, p.filename or "", p.sha256)):
            h.update(f"{p.slot}\0{p.filename if p.slot in named else ''}\0{p.sha256}\n".encode())
        h.update(json.dumps(self.options, sort_keys=True).encode())
        return h.hexdigest()


def invalid(message: str, code: str = "invalid_request") -> ApiError:
    return ApiError(422, code, message)


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number JSON allows; numbers must be finite")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text} is out of the range of finite numbers")
    return value


def loads_finite(text: str) -> Any:
    """json.loads refusing NaN, Infinity and numbers too large to be finite (ValueError)."""
    return json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float)


def non_finite(value: Any, where: str = "") -> str | None:
    """Where in a parsed JSON value a NaN or infinite number is, or None."""
    if isinstance(value, float) and not math.isfinite(value):
        return where or "the value"
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, item in items:
        found = non_finite(item, f"{where}.{key}" if where else str(key))
        if found:
            return found
    return None


class _Checker:
    """The rules of one request: pixel cap, the config's aspect tolerance and instance cap."""

    def __init__(self, settings: Settings, tolerance: float, max_instances: int, config: PipelineConfig):
        self.config = config
        self.max_pixels = settings.max_image_pixels
        self.zip_limits = ZipLimits.from_settings(settings)
        self.tolerance = tolerance
        self.max_instances = max_instances
        self.zip_masks: dict[str, int] = {}  # masks per view folder of a scene zip
        self.zip_views: set[str] = set()  # the views of a scene zip's panoramas/
        self.zip_boxes: dict[str, dict[str, Any]] = {}  # a scene zip's boxes.json, keyed by view

    def panorama(self, what: str, f: IO[bytes]) -> str:
        info = image_info(what, f, PANORAMA_FORMATS, self.max_pixels)
        check_two_to_one(what, info, self.tolerance, "not_equirectangular", _PANORAMA_RULE)
        return info.ext

    def mask(self, what: str, f: IO[bytes], inside: bool = True) -> str:
        """Checks a mask (or, inside=False, a label map): format, shape and, for a
        mask, at least one pixel inside (the pipeline's rule: brightest channel > 127)."""
        info = image_info(what, f, ("png",), self.max_pixels)
        check_two_to_one(what, info, self.tolerance, "mask_size", _MASK_RULE)
        if inside:
            try:
                empty = not (info.bright if info.bright is not None else mask_has_inside(f))
            finally:
                f.seek(0)
            if empty:
                raise invalid(
                    f"{what} has no pixel inside (none brighter than 127); a mask is white (255) where its "
                    "object is - send a mask that covers the object, or leave it out",
                    "empty_mask",
                )
        return info.ext

    def depth(self, what: str, f: IO[bytes]) -> str:
        head = f.read(8)
        f.seek(0)
        info = None  # a .npy
        if not head.startswith(b"\x93NUMPY"):
            try:
                info = image_info(what, f, ("png", "exr"), self.max_pixels)
            except ApiError as exc:
                if exc.status != 415:
                    raise
                raise ApiError(
                    415,
                    "unsupported_media_type",
                    f"{what} must be a 16-bit PNG in millimetres, a .npy or an .exr in metres (ray length)",
                ) from None
        try:
            shape = depth_shape(what, f, info)
        except DepthError as exc:
            raise invalid(str(exc), "invalid_depth") from None
        finally:
            f.seek(0)
        ext = "npy" if info is None else info.ext
        if shape is None:
            return ext
        h, w = shape
        if abs(w / (2.0 * h) - 1.0) > self.tolerance:
            raise invalid(
                f"{what} is {w} x {h} values; depth must be an equirectangular 2:1 map of the panorama's "
                f"view (width = 2 x height, within {self.tolerance:.0%})",
                "invalid_depth",
            )
        return ext

    def label_map(self, what: str, f: IO[bytes]) -> str:
        ext = self.mask(what, f, inside=False)
        try:
            n = label_ids(f)
        finally:
            f.seek(0)
        if n == 0:
            raise invalid(
                f"{what} has no instance (every pixel is 0); mark each object with its own id 1, 2, ...", "no_instances"
            )
        self.count(what, n)
        return ext

    def count(self, what: str, n: int) -> None:
        if n > self.max_instances:
            raise invalid(
                f"{what} holds {n} instances, more than inputs.max_instances = {self.max_instances}; "
                "send fewer (merge or drop some), or raise the cap in options, e.g. "
                '{"inputs": {"max_instances": 128}}',
                "too_many_instances",
            )

    def zipped(self, kind: str, name: str, f: IO[bytes]) -> None:
        if kind == "boxes":
            boxes = _json_value(f"scene zip member {name!r}", f)
            if not isinstance(boxes, dict) or not all(isinstance(v, dict) for v in boxes.values()):
                raise invalid(
                    f'scene zip member {name!r} holds box prompts keyed by view: {{"<view>": {{"chair_1": '
                    "[x0, y0, x1, y1]}}, ...}} with <view> the name of panoramas/<view>.png"
                )
            self.zip_boxes = boxes
            return
        check = {"panorama": self.panorama, "mask": self.mask, "depth": self.depth}[kind]
        check(f"scene zip member {name!r}", f)
        parts = name.split("/")
        if kind == "mask" and len(parts) >= 3 and parts[-3] == "masks":
            self.zip_masks[parts[-2]] = self.zip_masks.get(parts[-2], 0) + 1
        if kind == "panorama" and len(parts) >= 2 and parts[-2] == "panoramas":
            self.zip_views.add(parts[-1].rsplit(".", 1)[0])


def _read_part(value: UploadFile | str) -> tuple[IO[bytes], int, str]:
    """(file object at 0, size, sha256) of an uploaded file or text field."""
    f: IO[bytes] = value.file if isinstance(value, UploadFile) else io.BytesIO(value.encode())
    f.seek(0)
    h, size = hashlib.sha256(), 0
    for chunk in iter(lambda: f.read(1 << 20), b""):
        h.update(chunk)
        size += len(chunk)
    f.seek(0)
    return f, size, h.hexdigest()


def _json_value(slot: str, f: IO[bytes]) -> Any:
    try:
        return loads_finite(f.read().decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError is a ValueError
        raise invalid(f"{slot} is not valid JSON ({exc})") from None
    finally:
        f.seek(0)


def parse_scene_form(form: FormData, settings: Settings) -> SceneUpload:
    """The checked upload, or ApiError (422/415) saying what to fix."""
    values: dict[str, list[UploadFile | str]] = {}
    for name, value in form.multi_items():
        if name not in FIELDS:
            raise invalid(f"unknown form field {name!r}; fields are {', '.join(FIELDS)}")
        values.setdefault(name, []).append(value)
    for name, items in values.items():
        if len(items) > 1 and not FIELDS[name]:
            raise invalid(f"form field {name!r} was given {len(items)} times; give it once")
    _check_combination(values)
    options = _options(values.get("options", [None])[0])
    config, queue = checked_config(options)
    views = _check_views(values) if len(values.get("panorama", ())) > 1 else None
    if "panorama" in values and not any(s in values for s in MASK_SOURCES):
        automatic_segmenter(config, "the panorama has no instances")
    checker = _Checker(settings, config.inputs.aspect_tolerance, config.inputs.max_instances, config)
    if "masks" in values:
        checker.count("the masks field", len(values["masks"]))
    for view, boxes in (views or {}).items():
        checker.count(f"boxes of view {view!r}", len(boxes))
    parts = []
    for slot in FIELDS:  # a fixed order: panorama first
        if slot == "options":
            continue
        for k, value in enumerate(values.get(slot, ())):
            parts.append(_part(slot, k, value, checker))
    names = [p.filename for p in parts if p.slot == "masks"]
    if len(set(names)) != len(names):
        raise invalid("two masks have the same file name; each instance needs its own <instance>.png")
    return SceneUpload(parts, queue, options)


def _check_combination(values: dict[str, list[Any]]) -> None:
    if ("panorama" in values) == ("scene" in values):
        raise invalid("send either a panorama (with masks, label_map, coco or boxes) or a scene zip")
    sources = [s for s in MASK_SOURCES if s in values]
    if "scene" in values and (sources or "depth" in values or "labels" in values):
        raise invalid("a scene zip carries its own masks and depth; send it alone (with options if needed)")
    if len(sources) > 1:
        raise invalid(f"give the instances one way: {' or '.join(sources)}, not several")
    if "labels" in values and "label_map" not in values:
        raise invalid("labels goes with label_map")
    if "poses" in values and len(values.get("panorama", ())) < 2:
        raise invalid(
            "poses places several panorama fields (one per view) in one frame; drop it for one panorama "
            "(a scene zip carries its own poses.json)"
        )


def _check_views(values: dict[str, list[Any]]) -> dict[str, dict[str, Any]]:
    """Several `panorama` fields, one per view of one room: each named <view>.<ext> by its
    file name, and `boxes` keyed by exactly those views ({view: {instance: box}}); the
    parsed boxes per view, or 422 naming the fields to fix."""
    others = [s for s in ("masks", "label_map", "labels", "coco", "depth") if s in values]
    example = '{"<view>": {"chair_1": [x0, y0, x1, y1]}}'
    if others:
        raise invalid(
            f"several panorama fields (one per view) take their instances from boxes keyed by view; "
            f"{', '.join(others)} name one panorama's: send boxes {example}, or a scene zip with "
            "panoramas/<view>.* and masks/<view>/<instance>.png"
        )
    views: list[str] = []
    for value in values["panorama"]:
        filename = value.filename if isinstance(value, UploadFile) else None
        stem = (filename or "").rsplit(".", 1)[0]
        if not filename or not MASK_NAME.match(stem + ".png"):
            raise invalid(
                f"panorama file name {filename!r}: with several panorama fields each file name is its view "
                "name, <view>.png or .jpg (letters, digits, _ . -), the keys of boxes"
            )
        if stem in views:
            raise invalid(f"two panorama fields have the view name {stem!r}; give each view its own file name")
        views.append(stem)
    if "boxes" not in values:
        raise invalid(f"several panorama fields need boxes keyed by view, e.g. {example} (views: {', '.join(views)})")
    f, _, _ = _read_part(values["boxes"][0])
    boxes = _json_value("boxes", f)
    if not isinstance(boxes, dict) or not all(isinstance(v, dict) for v in boxes.values()):
        raise invalid(f"boxes of several panorama fields is keyed by view: {example} (views: {', '.join(views)})")
    unknown, missing = sorted(set(boxes) - set(views)), [v for v in views if v not in boxes]
    if unknown or missing:
        raise invalid(
            "boxes and the panorama fields name different views: "
            + "; ".join(
                ([f"boxes has {', '.join(unknown)}, which no panorama file is named after"] if unknown else [])
                + ([f"no boxes for {', '.join(missing)}"] if missing else [])
            )
            + f" (panorama views: {', '.join(views)})"
        )
    if "poses" in values:
        _check_poses(values["poses"][0], views)
    return boxes


def _check_poses(value: UploadFile | str, views: list[str]) -> None:
    """`poses`: every view's 4x4 camera-to-world (conventions section 7), or 422 naming the view."""
    f, _, _ = _read_part(value)
    poses = _json_value("poses", f)
    if not isinstance(poses, dict) or sorted(poses) != sorted(views):
        got = ", ".join(sorted(poses)) if isinstance(poses, dict) else type(poses).__name__
        raise invalid(
            f"poses must give every view's 4x4 camera-to-world, keyed by the panorama views {', '.join(views)} "
            f"(got {got}); leave it out to register the views from the images"
        )
    for view, pose in poses.items():
        rows = pose if isinstance(pose, list) and len(pose) == 4 else []
        if not (
            rows
            and all(isinstance(r, list) and len(r) == 4 and all(isinstance(x, (int, float)) for x in r) for r in rows)
            and rows[3] == [0, 0, 0, 1]
        ):
            raise invalid(f"poses of view {view!r} must be a 4x4 camera-to-world matrix with last row [0, 0, 0, 1]")


def automatic_segmenter(config: PipelineConfig, what: str) -> None:
    """422 `no_instances` unless the job's segment backend finds the objects and can run
    here; the message names the fields that give instances and the backend that finds them."""
    from pipeline import registry
    from pipeline.config import DETECTING_SEGMENTERS

    fields = (
        "add the form field masks (one <instance>.png per object, repeated), label_map (with labels), "
        "coco or boxes; or send a scene zip with masks/<view>/"
    )
    name = config.segment.backend
    if not config.segment.detects:
        raise invalid(
            f"{what}: {fields}; or let the server find the objects with the options "
            f'{{"segment": {{"backend": "{DETECTING_SEGMENTERS[0]}"}}}} where its models are installed '
            f"(`pano3d models`, docs/models.md); segment.backend={name} only segments boxes",
            "no_instances",
        )
    found = registry.get("segment", name).available()
    if not found.ok:
        raise invalid(
            f"{what} and segment.backend={name}, which would find the objects, cannot run on this server "
            f"({found.reason}); {fields}",
            "no_instances",
        )


def _options(value: UploadFile | str | None) -> dict[str, Any]:
    if value is None:
        return {}
    f, _, _ = _read_part(value)
    options = _json_value("options", f)
    if not isinstance(options, dict):
        raise invalid(
            'options must be a JSON object of pipeline config sections, e.g. {"align": {"upright": true}}',
            "invalid_options",
        )
    return options


def _part(slot: str, index: int, value: UploadFile | str, checker: _Checker) -> Part:
    filename = value.filename if isinstance(value, UploadFile) else None
    f, size, digest = _read_part(value)
    if size == 0:
        raise invalid(f"{slot} is empty")
    if slot == "panorama":  # the first as ever, further views numbered
        stored = f"panorama{'' if index == 0 else f'_{index}'}.{checker.panorama(slot, f)}"
    elif slot == "masks":
        if not filename or not MASK_NAME.match(filename):
            raise invalid(
                f"mask file name {filename!r} must be <instance>.png: letters, digits, _ . - "
                "(the label is the name without a trailing _<n>)"
            )
        checker.mask(f"mask {filename}", f)
        stored = f"masks/{index}.png"
    elif slot == "label_map":
        stored = f"label_map.{checker.label_map(f'label map {filename}' if filename else slot, f)}"
    elif slot in JSON_FIELDS:
        value = _json_value(slot, f)
        if slot == "boxes" and isinstance(value, dict):
            checker.count("boxes", len(value))
        elif slot == "coco" and isinstance(value, dict) and isinstance(value.get("annotations"), list):
            checker.count("coco", len(value["annotations"]))
        stored = f"{slot}.json"
    elif slot == "depth":
        stored = f"depth.{checker.depth(f'depth {filename}' if filename else slot, f)}"
    else:  # scene
        try:
            check_scene_zip(f, checker.zip_limits, checker.zipped)
        except SceneZipError as exc:
            raise invalid(str(exc), exc.code) from None
        finally:
            f.seek(0)
        if not checker.zip_masks and not checker.zip_boxes:
            automatic_segmenter(
                checker.config,
                "the scene zip has no masks (one <instance>.png per object in masks/<view>/ next to "
                "panoramas/<view>.png) and no boxes.json (box prompts keyed by view)",
            )
        for view, n in checker.zip_masks.items():
            checker.count(f"scene zip folder masks/{view}/", n)
        unknown = sorted(set(checker.zip_boxes) - checker.zip_views)
        if unknown:
            raise invalid(
                f"scene zip: boxes.json names views {', '.join(unknown)} that panoramas/ does not hold "
                f"(views: {', '.join(sorted(checker.zip_views))})"
            )
        for view, boxes in checker.zip_boxes.items():
            checker.count(f"scene zip boxes.json, view {view!r}", len(boxes))
        strays = sorted(set(checker.zip_masks) - checker.zip_views)
        if strays and len(checker.zip_views) > 1:  # one view: the worker names the missing folder, as ever
            raise invalid(
                f"scene zip: masks/{strays[0]}/ has no panorama panoramas/{strays[0]}.*; name each view's mask "
                f"folder after its panorama (views: {', '.join(sorted(checker.zip_views))})"
            )
        stored = "scene.zip"
    return Part(slot, filename, stored, f, size, digest)
