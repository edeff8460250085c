"""On-disk cache of library templates, one file per asset and template settings.

    $PANO3D_CACHE (default ~/.cache/pano3d)/templates/<settings key>/<asset hash>.npz

The asset hash covers the asset's catalogue entry (label, axes, sizes, file name) and
the bytes of its mesh file, so editing either re-renders that asset only, and two
libraries sharing an asset share its templates. Files are written to a temporary name
and renamed, so concurrent workers never read half a file.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from pipeline.assets import AssetLibrary
from pipeline.errors import Pano3DError
from pipeline.generators.templates import AssetTemplates, TemplateSettings, render_templates


def cache_root(override: str | Path | None = None) -> Path:
    """The cache folder: `override`, else $PANO3D_CACHE, else ~/.cache/pano3d."""
    if override is not None:
        return Path(override).expanduser()
    env = os.environ.get("PANO3D_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "pano3d"


def asset_hash(library: AssetLibrary, asset_id: str) -> str:
    """sha256 of the asset's catalogue entry and mesh file (hex, 32 characters)."""
    entry = library.entry(asset_id)
    h = hashlib.sha256(entry.model_dump_json().encode())
    h.update((library.folder / entry.file).read_bytes())
    return h.hexdigest()[:32]


def _load(path: Path) -> AssetTemplates | None:
    try:
        with np.load(path) as data:
            return AssetTemplates(**{k: data[k] for k in ("silhouette", "lab", "cover", "side")})
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
        return None  # missing or unreadable (e.g. an older layout): render again


def _save(path: Path, templates: AssetTemplates) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    # numpy's stub reads a **dict as if it could hold its allow_pickle keyword
    np.savez_compressed(tmp, **templates.arrays())  # type: ignore[arg-type]
    os.replace(tmp, path)


def library_templates(
    library: AssetLibrary,
    settings: TemplateSettings,
    ids: Iterable[str] | None = None,
    cache_dir: str | Path | None = None,
) -> dict[str, AssetTemplates]:
    """Templates of the given assets (default: all), from the cache or rendered and cached."""
    folder = cache_root(cache_dir) / "templates" / settings.key()
    out = {}
    for asset_id in library.ids() if ids is None else ids:
        path = folder / f"{asset_hash(library, asset_id)}.npz"
        templates = _load(path)
        if templates is None:
            templates = render_templates(library.load(asset_id), settings)
            try:
                _save(path, templates)
            except OSError as exc:
                raise Pano3DError(
                    f"cannot write the template cache {folder} ({exc}); set PANO3D_CACHE "
                    "or generate.cache_dir to a writable folder"
                ) from exc
        out[asset_id] = templates
    return out
