"""Asset library: meshes with their catalogue, loaded in the asset local frame
(conventions section 4: +Z up, centred on the bounding-box centre, largest side 1, front -Y).

The shipped library is Kenney's Furniture Kit (CC0, ``data/kenney/License.txt``).
"""

from pipeline.assets.catalogue import AssetEntry, Catalogue
from pipeline.assets.frame import normalize_to_local_frame
from pipeline.assets.library import AssetLibrary, library_for
from pipeline.assets.mesh_file import load_mesh_file

__all__ = ["AssetEntry", "AssetLibrary", "Catalogue", "library_for", "load_mesh_file", "normalize_to_local_frame"]
