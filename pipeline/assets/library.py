"""AssetLibrary: a folder of meshes plus its catalogue, loaded in the asset local frame.

``AssetLibrary.default()`` is the shipped Kenney Furniture Kit (CC0, 140 models);
``AssetLibrary.from_folder(path)`` reads a user's folder with the same catalogue format.
Loaded meshes are kept in a small LRU cache because synthetic rooms load the same
assets again and again; callers always get their own copy.
"""

from __future__ import annotations

import difflib
import threading
from collections import OrderedDict
from functools import cache, lru_cache
from importlib.resources import files
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.assets.catalogue import AssetEntry, Catalogue, read_catalogue
from pipeline.assets.frame import normalize_to_local_frame
from pipeline.errors import Pano3DError

if TYPE_CHECKING:
    import trimesh


def _key(text: str) -> str:
    """Case, hyphen and whitespace insensitive form of a label."""
    return " ".join(text.lower().replace("-", " ").replace("_", " ").split())


class AssetLibrary:
    """Catalogue entries by id and their meshes in the local frame (+Z up, front -Y,
    centred on the bounding-box centre, largest side 1)."""

    def __init__(self, folder: Path, catalogue: Catalogue, cache_size: int = 64) -> None:
        self.folder = folder
        self.catalogue = catalogue
        self._entries = {a.id: a for a in catalogue.assets}
        self._cache: OrderedDict[str, trimesh.Trimesh] = OrderedDict()
        self._cache_size = cache_size
        self._lock = threading.Lock()

    @classmethod
    def default(cls) -> AssetLibrary:
        """The shipped library (one shared instance, so its cache is shared too)."""
        return _default_library()

    @classmethod
    def from_folder(cls, path: str | Path, cache_size: int = 64) -> AssetLibrary:
        """A library over path/catalogue.json and the mesh files it lists."""
        folder = Path(path)
        return cls(folder, read_catalogue(folder), cache_size)

    def ids(self) -> list[str]:
        """Asset ids in catalogue order."""
        return list(self._entries)

    def room_types(self) -> tuple[str, ...]:
        """The room types the catalogue's entries name (`rooms`), sorted."""
        return tuple(sorted({r for e in self.catalogue.assets for r in e.rooms}))

    def entry(self, asset_id: str) -> AssetEntry:
        try:
            return self._entries[asset_id]
        except KeyError:
            close = difflib.get_close_matches(asset_id, self._entries, n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else "; see .ids() for the list"
            raise Pano3DError(f"no asset {asset_id!r} in {self.folder}{hint}") from None

    def find(self, label: str) -> list[str]:
        """Ids whose label, then whose synonyms, equal label (case and hyphen insensitive)."""
        key = _key(label)
        by_label = [a.id for a in self._entries.values() if _key(a.label) == key]
        by_synonym = [a.id for a in self._entries.values() if a.id not in by_label and key in map(_key, a.synonyms)]
        return by_label + by_synonym

    def load(self, asset_id: str) -> trimesh.Trimesh:
        """The asset's mesh in the local frame with its colours / texture (a fresh copy)."""
        return self._cached(asset_id).copy()

    def _cached(self, asset_id: str) -> trimesh.Trimesh:
        """The shared, cached local-frame mesh: never hand it out without copying."""
        entry = self.entry(asset_id)
        with self._lock:
            mesh = self._cache.get(asset_id)
            if mesh is not None:
                self._cache.move_to_end(asset_id)
                return mesh
        # Here, not at the top: the catalogue alone (labels, sizes: the API's prompt check)
        # needs no mesh reader, and trimesh with the scipy it loads takes a second to import.
        from pipeline.assets.mesh_file import load_mesh_file

        mesh = normalize_to_local_frame(load_mesh_file(self.folder / entry.file), entry.up, entry.front)
        with self._lock:
            self._cache[asset_id] = mesh
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return mesh

    def metric_scale(self, asset_id: str) -> np.ndarray:
        """(3,) per-axis scale taking the local-frame mesh to the entry's typical size (metres).

        This is the diag(sx, sy, sz) of an object transform T (conventions section 4).
        A flat axis (zero extent, e.g. a rug modelled as a plane) gets the largest scale.
        """
        extents = self._cached(asset_id).extents
        size = np.asarray(self.entry(asset_id).size, dtype=np.float64)
        flat = extents < 1e-9
        return np.where(flat, size.max(), size / np.where(flat, 1.0, extents))

    def load_metric(self, asset_id: str) -> trimesh.Trimesh:
        """The local-frame mesh scaled to its typical size in metres (still centred, +Z up, front -Y)."""
        mesh = self.load(asset_id)
        mesh.apply_transform(np.diag([*self.metric_scale(asset_id), 1.0]))
        return mesh


@lru_cache(maxsize=4)
def library_for(folder: str | None) -> AssetLibrary:
    """The library a config selects (`generate.library`): the shipped one for None, else
    the folder's. One instance per folder per process, so their mesh caches are shared."""
    return AssetLibrary.default() if folder is None else AssetLibrary.from_folder(folder)


@cache
def _default_library() -> AssetLibrary:
    return AssetLibrary.from_folder(Path(str(files("pipeline.assets") / "data" / "kenney")))
