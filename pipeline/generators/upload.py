"""The `upload` generator: the user's own mesh for an instance (GLB / glTF / OBJ / PLY /
STL / OFF), e.g. from TRELLIS, Hunyuan3D, Meshy or an artist, normalised to the asset
local frame.

glTF files are +Y up by specification; other formats state no axes, so their up axis
(and front) come from the config (default +Y up, front +Z: what Blender, TRELLIS and
most exporters write).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.assets import load_mesh_file, normalize_to_local_frame
from pipeline.assets.mesh_file import SUPPORTED_SUFFIXES
from pipeline.errors import Pano3DError
from pipeline.scene import Asset, CropView

GLTF_SUFFIXES = (".glb", ".gltf")


class UploadGenerator:
    """One uploaded file, always the same candidate (score 1: the user chose it)."""

    name = "upload"

    def __init__(self, path: str | Path, up: str = "+y", front: str | None = None) -> None:
        self.path = Path(path)
        self.up = up
        self.front = front

    def generate(self, view: CropView, label: str | None, seed: int) -> list[Asset]:
        up, front = ("+y", "+z") if self.path.suffix.lower() in GLTF_SUFFIXES else (self.up, self.front)
        mesh = normalize_to_local_frame(load_mesh_file(self.path), up, front)
        return [Asset(source=f"upload:{self.path.name}", mesh=mesh, score=1.0)]


def match_uploads(folder: str | Path, instance_names: list[str]) -> tuple[dict[str, str], list[str]]:
    """Mesh files of a folder matched to instances by file stem (case-insensitive):
    ({instance name: path}, [names of files that match no instance])."""
    folder = Path(folder)
    if not folder.is_dir():
        raise Pano3DError(f"--assets {folder} is not a folder; give a folder of <instance>.glb|obj|ply files")
    by_key = {n.lower(): n for n in instance_names}
    matched, unmatched = {}, []
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() not in SUPPORTED_SUFFIXES:
            continue
        name = by_key.get(path.stem.lower())
        if name is None:
            unmatched.append(path.name)
        else:
            matched[name] = str(path)
    return matched, unmatched
