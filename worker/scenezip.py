"""Scene folders as zip files: checked before queueing (API), extracted in the worker.

A member may not be absolute, contain `..` or backslashes, or be a symlink: any of
those could write outside the extraction folder. Against zip bombs, the member count,
each member's compression ratio and the total uncompressed size are bounded twice:
from the sizes the zip declares (refused before a byte is inflated), and again by
counting the bytes as they are decompressed (`_Counter`), whether they go nowhere
(the API's check) or to disk (the worker's extraction). Python's zipfile also never
returns more bytes for a member than it declares (a CRC mismatch fails), so a zip
whose headers lie ends as a damaged member, never as more bytes than the bounds.
"""

from __future__ import annotations

import shutil
import stat
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, BinaryIO

from pipeline.errors import Pano3DError
from service.settings import Settings

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".tif", ".tiff", ".exr", ".hdr")
#: Scene-folder subfolders whose files are checked like uploaded images.
_FOLDER_KINDS = {"panoramas": "panorama", "masks": "mask", "depth": "depth"}


class SceneZipError(Pano3DError):
    """A scene zip that is refused; `code` is the API's error code for it."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


#: Bytes any member may inflate to beyond `max_ratio` x its compressed size (tiny text members).
RATIO_SLACK = 1 << 20


@dataclass(frozen=True)
class ZipLimits:
    max_bytes: int  # total uncompressed size
    max_files: int
    max_ratio: float = 200.0  # uncompressed / compressed size of one member

    @classmethod
    def from_settings(cls, settings: Settings) -> ZipLimits:
        return cls(settings.max_zip_bytes, settings.max_zip_files, settings.max_zip_ratio)

    def member_bound(self, info: zipfile.ZipInfo) -> int:
        """Most bytes member `info` may inflate to."""
        return int(self.max_ratio * info.compress_size) + RATIO_SLACK


def _too_large(total: int, limits: ZipLimits) -> SceneZipError:
    return SceneZipError(
        "zip_too_large",
        f"scene zip unpacks to more than {total / 2**20:.0f} MiB, over the limit "
        f"of {limits.max_bytes / 2**20:.0f} MiB (PANO3D_MAX_ZIP_BYTES); send a "
        "smaller scene",
    )


def _too_compressed(info: zipfile.ZipInfo, limits: ZipLimits) -> SceneZipError:
    return SceneZipError(
        "zip_too_large",
        f"scene zip member {info.filename!r} inflates more than {limits.max_ratio:g} "
        "times its compressed size (PANO3D_MAX_ZIP_RATIO), as zip bombs do; "
        "send the scene's real files",
    )


class _Counter:
    """Bytes inflated so far across a zip's members, checked against the limits as they come."""

    def __init__(self, limits: ZipLimits):
        self.limits = limits
        self.total = 0

    def copy(self, zf: zipfile.ZipFile, info: zipfile.ZipInfo, out: BinaryIO | None) -> None:
        """Inflate member `info` into `out` (None: nowhere), SceneZipError past a bound."""
        bound, produced = self.limits.member_bound(info), 0
        try:
            with zf.open(info) as src:
                for chunk in iter(lambda: src.read(1 << 20), b""):
                    produced += len(chunk)
                    self.total += len(chunk)
                    if produced > bound:
                        raise _too_compressed(info, self.limits)
                    if self.total > self.limits.max_bytes:
                        raise _too_large(self.total, self.limits)
                    if out is not None:
                        out.write(chunk)
        except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as exc:
            raise SceneZipError(
                "invalid_request",
                f"scene zip member {info.filename!r} cannot be unpacked ({exc}); "
                "zip the scene folder again (deflate or store)",
            ) from None


def _open(source: str | Path | IO[bytes]) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(source)
    except (zipfile.BadZipFile, OSError):
        raise SceneZipError(
            "invalid_request", "scene is not a zip file; zip a scene folder (panoramas/, masks/, depth/)"
        ) from None


def safe_members(zf: zipfile.ZipFile, limits: ZipLimits) -> list[zipfile.ZipInfo]:
    """The zip's members, or SceneZipError naming the first unsafe one or the bound exceeded."""
    infos = zf.infolist()
    if len(infos) > limits.max_files:
        raise SceneZipError(
            "zip_too_large",
            f"scene zip has {len(infos)} members, more than the limit of "
            f"{limits.max_files}; send only the scene folder",
        )
    for info in infos:  # before the total: a bomb is named as one
        if info.file_size > limits.member_bound(info):
            raise _too_compressed(info, limits)
    total = sum(info.file_size for info in infos)
    if total > limits.max_bytes:
        raise _too_large(total, limits)
    for info in infos:
        name = info.filename
        path = PurePosixPath(name)
        if name.startswith("/") or "\\" in name or ".." in path.parts or (path.parts and ":" in path.parts[0]):
            raise SceneZipError(
                "unsafe_zip", f"scene zip member {name!r} has an absolute or parent path; zip the folder's contents"
            )
        if stat.S_ISLNK(info.external_attr >> 16):
            raise SceneZipError("unsafe_zip", f"scene zip member {name!r} is a symbolic link; zip the files themselves")
    return infos


def scene_root(names: list[str]) -> str:
    """The folder inside the zip that holds `panoramas/` ("" for the zip's root), so that
    both `zip -r s.zip scene` and `cd scene && zip -r ../s.zip .` work."""
    roots = set()
    for name in names:
        parts = PurePosixPath(name).parts
        if parts and parts[0] == "__MACOSX":  # resource forks macOS adds to zips
            continue
        if len(parts) >= 2 and parts[-2] == "panoramas" and parts[-1].lower().endswith(_IMAGE_SUFFIXES):
            roots.add("/".join(parts[:-2]))
    if not roots:
        raise SceneZipError(
            "invalid_request",
            "scene zip has no panoramas/<view>.png|.jpg; it must hold a scene "
            "folder (panoramas/, masks/<view>/, optional depth/)",
        )
    if len(roots) > 1:
        raise SceneZipError(
            "invalid_request", f"scene zip holds several scene folders ({', '.join(sorted(roots))}); send one"
        )
    return roots.pop()


def check_scene_zip(
    source: str | Path | IO[bytes], limits: ZipLimits, check_member: Callable[[str, str, IO[bytes]], None] | None = None
) -> None:
    """SceneZipError unless `source` is a safe zip of one scene folder; `check_member(kind,
    name, file)` is called for each file in its panoramas/, masks/ and depth/ folders
    (kind "panorama", "mask" or "depth") and for its boxes.json (kind "boxes")."""
    with _open(source) as zf:
        members = safe_members(zf, limits)
        root = scene_root([m.filename for m in members])
        counter = _Counter(limits)
        for info in members:  # every byte inflated once, to nowhere, before any is looked at
            if not info.is_dir():
                counter.copy(zf, info, None)
        if check_member is None:
            return
        skip = len(PurePosixPath(root).parts)
        for info in members:
            parts = PurePosixPath(info.filename).parts
            if info.is_dir() or (root and not info.filename.startswith(root + "/")):
                continue
            if len(parts) >= skip + 2:
                kind = _FOLDER_KINDS.get(parts[skip])
            else:
                kind = "boxes" if parts[skip:] == ("boxes.json",) else None
            if kind is not None:
                with zf.open(info) as member:
                    check_member(kind, info.filename, member)


def unpacked_size(source: str | Path) -> int:
    """The total uncompressed size a zip declares (extraction stops at its limit anyway)."""
    with _open(source) as zf:
        return sum(info.file_size for info in zf.infolist())


def extract_scene_zip(source: str | Path, dest: str | Path, limits: ZipLimits) -> Path:
    """Extract the checked zip into `dest`; returns the scene folder inside it."""
    dest = Path(dest)
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    with _open(source) as zf:
        members = safe_members(zf, limits)
        root = scene_root([m.filename for m in members])
        counter = _Counter(limits)
        inside = dest.resolve()
        for info in members:
            target = dest / info.filename
            if not target.resolve().is_relative_to(inside):  # safe_members refused it already; never write there
                raise SceneZipError("unsafe_zip", f"scene zip member {info.filename!r} leaves the scene folder")
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            with open(target, "wb") as out:
                counter.copy(zf, info, out)
    return dest / root if root else dest
