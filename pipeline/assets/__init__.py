"""Asset library: meshes with their catalogue, loaded in the asset local frame
(conventions section 4: +Z up, centred on the bounding-box centre, largest side 1, front -Y).

The shipped library is Kenney's Furniture Kit (CC0, ``data/kenney/License.txt``).
"""

from typing import TYPE_CHECKING, Any

from pipeline.assets.catalogue import AssetEntry, Catalogue
from pipeline.assets.frame import normalize_to_local_frame
from pipeline.assets.library import AssetLibrary, library_for

if TYPE_CHECKING:
    from pipeline.assets.mesh_file import load_mesh_file

__all__ = ["AssetEntry", "AssetLibrary", "Catalogue", "library_for", "load_mesh_file", "normalize_to_local_frame"]


def __getattr__(name: str) -> Any:
    # The mesh reader on first use: it imports trimesh, which the catalogue does not need.
    if name == "load_mesh_file":
        from pipeline.assets.mesh_file import load_mesh_file

        return load_mesh_file
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
