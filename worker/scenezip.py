"""Scene folders as zip files: checked before queueing (API), extracted in the worker.

A member may not be absolute, contain `..` or backslashes, or be a symlink: any of
those could write outside the extraction folder. The size and count bounds against
zip bombs come with the hardening issue.
"""

from __future__ import annotations

import shutil
import stat
import zipfile
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from pipeline.errors import Pano3DError

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".tif", ".tiff", ".exr", ".hdr")


def _open(source: str | Path | BinaryIO) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(source)
    except (zipfile.BadZipFile, OSError):
        raise Pano3DError("scene is not a zip file; zip a scene folder (panoramas/, masks/, depth/)") from None


def safe_members(zf: zipfile.ZipFile) -> list[zipfile.ZipInfo]:
    """The zip's members, or Pano3DError naming the first unsafe one."""
    members = []
    for info in zf.infolist():
        name = info.filename
        path = PurePosixPath(name)
        if name.startswith("/") or "\\" in name or ".." in path.parts or (path.parts and ":" in path.parts[0]):
            raise Pano3DError(f"scene zip member {name!r} has an absolute or parent path; zip the folder's contents")
        if stat.S_ISLNK(info.external_attr >> 16):
            raise Pano3DError(f"scene zip member {name!r} is a symbolic link; zip the files themselves")
        members.append(info)
    return members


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
        raise Pano3DError("scene zip has no panoramas/<view>.png|.jpg; it must hold a scene folder "
                          "(panoramas/, masks/<view>/, optional depth/)")
    if len(roots) > 1:
        raise Pano3DError(f"scene zip holds several scene folders ({', '.join(sorted(roots))}); send one")
    return roots.pop()


def check_scene_zip(source: str | Path | BinaryIO) -> None:
    """Pano3DError unless `source` is a safe zip of one scene folder."""
    with _open(source) as zf:
        scene_root([m.filename for m in safe_members(zf)])


def extract_scene_zip(source: str | Path, dest: str | Path) -> Path:
    """Extract the checked zip into `dest`; returns the scene folder inside it."""
    dest = Path(dest)
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    with _open(source) as zf:
        members = safe_members(zf)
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
