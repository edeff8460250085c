"""Storing a finished job's files and describing them in the job object."""

from __future__ import annotations

import tempfile
import time
import zipfile
from pathlib import Path

from service.schemas import OutputFile
from service.storage import NotFound, Storage, job_key, sha256_file

#: The archive of every other output, made on request.
ZIP_NAME = "scene.zip"
_CONTENT_TYPES = {
    ".glb": "model/gltf-binary",
    ".gltf": "model/gltf+json",
    ".json": "application/json",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".zip": "application/zip",
    # PLY has no registered media type; viewers go by the file name.
    ".ply": "application/octet-stream",
}
#: Every media type an output is served with.
MEDIA_TYPES = sorted(set(_CONTENT_TYPES.values()))
#: Formats that are already compressed gain nothing from deflate.
_STORED = (".png", ".jpg", ".zip")


def content_type(name: str) -> str:
    return _CONTENT_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")


def publish_outputs(job_id: str, files: dict[str, str], storage: Storage) -> list[OutputFile]:
    """Upload `files` (name -> local path); returns the job object's `outputs`, sorted by
    name. The scene.zip of them all is made only when asked for (`build_scene_zip`)."""
    outputs = []
    for name in sorted(files):
        info = storage.put_file(job_key(job_id, "outputs", name), files[name])
        outputs.append(
            OutputFile(
                name=name,
                size=info.size,
                sha256=sha256_file(files[name]),
                content_type=content_type(name),
                url=f"/v1/jobs/{job_id}/files/{name}",
            )
        )
    return outputs


def build_scene_zip(job_id: str, outputs: list[OutputFile], storage: Storage) -> str:
    """Zip a finished job's stored outputs into its `outputs/scene.zip` (once: later
    calls find it); returns the storage key. Most jobs are never zipped, so the zip is
    made when its first download asks for it, not by every job."""
    key = job_key(job_id, "outputs", ZIP_NAME)
    try:
        storage.stat(key)
        return key
    except NotFound:
        pass
    with tempfile.TemporaryDirectory(prefix="pano3d-zip-") as tmp:
        archive = Path(tmp) / ZIP_NAME
        with zipfile.ZipFile(archive, "w") as zf:
            for o in outputs:
                method = zipfile.ZIP_STORED if o.name.lower().endswith(_STORED) else zipfile.ZIP_DEFLATED
                member = zipfile.ZipInfo(o.name, time.gmtime()[:6])
                member.compress_type = method
                with zf.open(member, "w") as out:
                    for chunk in storage.stream(job_key(job_id, "outputs", o.name)):
                        out.write(chunk)
        storage.put_file(key, archive)
    return key
