"""Checking a `POST /v1/jobs` form before anything is stored or queued.

Every file is identified by its bytes (magic numbers), never by its name or declared
content type, and gets a server-chosen name in the job's input area; only mask file
names are kept, as instance names, after checking them against the scene-folder rule.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass, field
from typing import Any, BinaryIO

from PIL import Image, UnidentifiedImageError
from starlette.datastructures import FormData, UploadFile

from api.errors import ApiError
from pipeline.errors import Pano3DError
from worker.inputs import MASK_NAME
from worker.scenezip import check_scene_zip

#: Form fields and whether they may repeat.
FIELDS = {"panorama": False, "masks": True, "label_map": False, "labels": False, "coco": False, "boxes": False,
          "depth": False, "scene": False, "options": False}
JSON_FIELDS = ("labels", "coco", "boxes")
MASK_SOURCES = ("masks", "label_map", "coco", "boxes")
_RASTER = {b"\x89PNG\r\n\x1a\n": "png", b"\xff\xd8\xff": "jpg", b"II*\x00": "tif", b"MM\x00*": "tif"}
_PILLOW_FORMATS = {"png": "PNG", "jpg": "JPEG", "webp": "WEBP", "tif": "TIFF"}


@dataclass
class Part:
    slot: str
    filename: str | None
    stored_as: str
    data: BinaryIO
    size: int
    sha256: str


@dataclass
class SceneUpload:
    parts: list[Part]
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def fingerprint(self) -> str:
        """Same fields, files and options -> same fingerprint (mask order does not matter)."""
        h = hashlib.sha256()
        for p in sorted(self.parts, key=lambda p: (p.slot, p.filename or "", p.sha256)):
            h.update(f"{p.slot}\0{p.filename if p.slot == 'masks' else ''}\0{p.sha256}\n".encode())
        h.update(json.dumps(self.options, sort_keys=True).encode())
        return h.hexdigest()


def invalid(message: str, code: str = "invalid_request") -> ApiError:
    return ApiError(422, code, message)


def sniff_image(head: bytes) -> str | None:
    """File extension of a panorama/mask format the pipeline decodes, from its first bytes."""
    for magic, ext in _RASTER.items():
        if head.startswith(magic):
            return ext
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "webp"
    if head[:4] == b"\x76\x2f\x31\x01":
        return "exr"
    if head.startswith((b"#?RADIANCE", b"#?RGBE")):
        return "hdr"
    return None


def _read_part(value: UploadFile | str) -> tuple[BinaryIO, int, str, bytes]:
    """(file object at 0, size, sha256, first 64 bytes) of an uploaded file or text field."""
    f: BinaryIO = value.file if isinstance(value, UploadFile) else io.BytesIO(value.encode())
    f.seek(0)
    h, size = hashlib.sha256(), 0
    for chunk in iter(lambda: f.read(1 << 20), b""):
        h.update(chunk)
        size += len(chunk)
    f.seek(0)
    head = f.read(64)
    f.seek(0)
    return f, size, h.hexdigest(), head


def _check_image(slot: str, f: BinaryIO, head: bytes, allowed: tuple[str, ...]) -> str:
    ext = sniff_image(head)
    if ext is None or ext not in allowed:
        kinds = ", ".join(e.upper() for e in allowed)
        raise ApiError(415, "unsupported_media_type", f"{slot} is not an image of a supported format; send {kinds}")
    if ext in _PILLOW_FORMATS:
        try:
            with Image.open(f, formats=[_PILLOW_FORMATS[ext]]) as im:
                im.size  # noqa: B018  (the header parses: dimensions are readable)
        except (UnidentifiedImageError, OSError, SyntaxError):
            raise ApiError(415, "unsupported_media_type",
                           f"{slot} starts like a {ext.upper()} image but its header cannot be read; "
                           "the file is damaged or truncated") from None
        finally:
            f.seek(0)
    return ext


def _json_value(slot: str, f: BinaryIO) -> Any:
    try:
        return json.loads(f.read().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise invalid(f"{slot} is not valid JSON ({exc})") from None
    finally:
        f.seek(0)


def _depth_ext(head: bytes) -> str:
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head[:4] == b"\x76\x2f\x31\x01":
        return "exr"
    raise ApiError(415, "unsupported_media_type",
                   "depth must be a 16-bit PNG in millimetres, a .npy or an .exr in metres (ray length)")


def parse_scene_form(form: FormData) -> SceneUpload:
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
    parts = []
    for slot, items in values.items():
        if slot == "options":
            continue
        for k, value in enumerate(items):
            parts.append(_part(slot, k, value))
    names = [p.filename for p in parts if p.slot == "masks"]
    if len(set(names)) != len(names):
        raise invalid("two masks have the same file name; each instance needs its own <instance>.png")
    return SceneUpload(parts, options)


def _check_combination(values: dict[str, list]) -> None:
    if ("panorama" in values) == ("scene" in values):
        raise invalid("send either a panorama (with masks, label_map, coco or boxes) or a scene zip")
    sources = [s for s in MASK_SOURCES if s in values]
    if "scene" in values and (sources or "depth" in values or "labels" in values):
        raise invalid("a scene zip carries its own masks and depth; send it alone (with options if needed)")
    if len(sources) > 1:
        raise invalid(f"give the instances one way: {' or '.join(sources)}, not several")
    if "labels" in values and "label_map" not in values:
        raise invalid("labels goes with label_map")


def _options(value: UploadFile | str | None) -> dict[str, Any]:
    if value is None:
        return {}
    f, _, _, _ = _read_part(value)
    options = _json_value("options", f)
    if not isinstance(options, dict):
        raise invalid('options must be a JSON object of pipeline config sections, e.g. {"align": {"upright": true}}',
                      "invalid_options")
    return options


def _part(slot: str, index: int, value: UploadFile | str) -> Part:
    filename = value.filename if isinstance(value, UploadFile) else None
    f, size, digest, head = _read_part(value)
    if size == 0:
        raise invalid(f"{slot} is empty")
    if slot == "panorama":
        stored = f"panorama.{_check_image(slot, f, head, ('png', 'jpg', 'webp', 'tif', 'exr', 'hdr'))}"
    elif slot == "masks":
        if not filename or not MASK_NAME.match(filename):
            raise invalid(f"mask file name {filename!r} must be <instance>.png: letters, digits, _ . - "
                          "(the label is the name without a trailing _<n>)")
        _check_image(f"mask {filename}", f, head, ("png",))
        stored = f"masks/{index}.png"
    elif slot == "label_map":
        stored = f"label_map.{_check_image(slot, f, head, ('png',))}"
    elif slot in JSON_FIELDS:
        _json_value(slot, f)
        stored = f"{slot}.json"
    elif slot == "depth":
        stored = f"depth.{_depth_ext(head)}"
    else:  # scene
        try:
            check_scene_zip(f)
        except Pano3DError as exc:
            raise invalid(str(exc)) from None
        finally:
            f.seek(0)
        stored = "scene.zip"
    return Part(slot, filename, stored, f, size, digest)
