"""Storing a finished job's files and describing them in the job object."""

from __future__ import annotations

import zipfile
from pathlib import Path

from worker.schemas import OutputFile
from worker.storage import Storage, job_key, sha256_file

#: The archive of every other output.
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
#: Formats that are already compressed gain nothing from deflate.
_STORED = (".png", ".jpg", ".zip")


def content_type(name: str) -> str:
    return _CONTENT_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")


def publish_outputs(job_id: str, files: dict[str, str], storage: Storage, zip_dir: Path) -> list[OutputFile]:
    """Upload `files` (name -> local path) and a scene.zip of all of them; returns the
    job object's `outputs`, sorted by name with scene.zip last."""
    names = sorted(files)
    archive = zip_dir / ZIP_NAME
    archive.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(archive, "w") as zf:
        for name in names:
            method = zipfile.ZIP_STORED if name.lower().endswith(_STORED) else zipfile.ZIP_DEFLATED
            zf.write(files[name], name, compress_type=method)
    outputs = []
    for name, path in [(n, files[n]) for n in names] + [(ZIP_NAME, str(archive))]:
        info = storage.put_file(job_key(job_id, "outputs", name), path)
        outputs.append(OutputFile(name=name, size=info.size, sha256=sha256_file(path), content_type=content_type(name),
                                  url=f"/v1/jobs/{job_id}/files/{name}"))
    return outputs
