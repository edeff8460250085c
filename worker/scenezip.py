"""Scene folders as zip files: checked before queueing (API), extracted in the worker.

A member may not be absolute, contain `..` or backslashes, or be a symlink: any of
those could write outside the extraction folder. Against zip bombs, the member count
and the total uncompressed size are bounded before anything is extracted. The sizes
are the ones the zip declares, which is enough: Python's zipfile never returns more
bytes for a member than its declared size (and fails on a CRC mismatch), so a zip
that lies about its sizes cannot unpack to more than the bound either.
"""

from __future__ import annotations

import shutil
import stat
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from pipeline.errors import Pano3DError
from worker.settings import Settings

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".tif", ".tiff", ".exr", ".hdr")
#: Scene-folder subfolders whose files are checked like uploaded images.
_FOLDER_KINDS = {"panoramas": "panorama", "masks": "mask", "depth": "depth"}


class SceneZipError(Pano3DError):
    """A scene zip that is refused; `code` is the API's error code for it."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class ZipLimits:
    max_bytes: int    # total uncompressed size
    max_files: int

    @classmethod
    def from_settings(cls, settings: Settings) -> "ZipLimits":
        return cls(settings.max_zip_bytes, settings.max_zip_files)


def _open(source: str | Path | BinaryIO) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(source)
    except (zipfile.BadZipFile, OSError):
        raise SceneZipError("invalid_request", "scene is not a zip file; zip a scene folder (panoramas/, masks/, "
                                           "depth/)") from None


def safe_members(zf: zipfile.ZipFile, limits: ZipLimits) -> list[zipfile.ZipInfo]:
    """The zip's members, or SceneZipError naming the first unsafe one or the bound exceeded."""
    infos = zf.infolist()
    if len(infos) > limits.max_files:
        raise SceneZipError("zip_too_large", f"scene zip has {len(infos)} members, more than the limit of "
                                             f"{limits.max_files}; send only the scene folder")
    total = sum(info.file_size for info in infos)
    if total > limits.max_bytes:
        raise SceneZipError("zip_too_large", f"scene zip unpacks to {total / 2**20:.0f} MiB, more than the limit "
                                             f"of {limits.max_bytes / 2**20:.0f} MiB; send a smaller scene")
    for info in infos:
        name = info.filename
        path = PurePosixPath(name)
        if name.startswith("/") or "\\" in name or ".." in path.parts or (path.parts and ":" in path.parts[0]):
            raise SceneZipError("unsafe_zip", f"scene zip member {name!r} has an absolute or parent path; zip the "
                                              "folder's contents")
        if stat.S_ISLNK(info.external_attr >> 16):
            raise SceneZipError("unsafe_zip", f"scene zip member {name!r} is a symbolic link; zip the files "
                                              "themselves")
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
        raise SceneZipError("invalid_request", "scene zip has no panoramas/<view>.png|.jpg; it must hold a scene "
                                           "folder (panoramas/, masks/<view>/, optional depth/)")
    if len(roots) > 1:
        raise SceneZipError("invalid_request", f"scene zip holds several scene folders ({', '.join(sorted(roots))}); "
                                           "send one")
    return roots.pop()


def check_scene_zip(source: str | Path | BinaryIO, limits: ZipLimits,
                    check_image: Callable[[str, str, BinaryIO], None] | None = None) -> None:
    """SceneZipError unless `source` is a safe zip of one scene folder; `check_image(kind,
    name, file)` is called for each file in its panoramas/, masks/ and depth/ folders
    (kind "panorama", "mask" or "depth")."""
    with _open(source) as zf:
        members = safe_members(zf, limits)
        root = scene_root([m.filename for m in members])
        if check_image is None:
            return
        skip = len(PurePosixPath(root).parts)
        for info in members:
            parts = PurePosixPath(info.filename).parts
            if info.is_dir() or (root and not info.filename.startswith(root + "/")) or len(parts) < skip + 2:
                continue
            kind = _FOLDER_KINDS.get(parts[skip])
            if kind is not None:
                with zf.open(info) as member:
                    check_image(kind, info.filename, member)


def extract_scene_zip(source: str | Path, dest: str | Path, limits: ZipLimits) -> Path:
    """Extract the checked zip into `dest`; returns the scene folder inside it."""
    dest = Path(dest)
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    with _open(source) as zf:
        members = safe_members(zf, limits)
        root = scene_root([m.filename for m in members])
        for info in members:
            target = dest / info.filename
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            with zf.open(info) as src, open(target, "wb") as out:
                shutil.copyfileobj(src, out)
    return dest / root if root else dest
