"""The asset catalogue: one JSON file per asset folder (format in docs/assets.md).

    {"format": "pano3d-asset-catalogue", "version": 1, "name": ..., "license": ...,
     "attribution": ..., "assets": [AssetEntry, ...]}

Sizes are metres in the asset local frame's axes after normalisation:
(width along X, depth along Y (front-back), height along Z).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from pipeline.assets.frame import canonical_axis, rotation_to_local
from pipeline.errors import Pano3DError

FORMAT = "pano3d-asset-catalogue"
VERSION = 1
CATALOGUE_FILE = "catalogue.json"

Placement = Literal["floor", "against-wall", "on-top-of", "wall-mounted", "ceiling"]
Size = tuple[float, float, float]


class AssetEntry(BaseModel):
    """One asset of a catalogue (immutable).

    size / size_min / size_max: (width, depth, height) in metres along the local
    X, Y, Z axes; size is the typical real-world size, [size_min, size_max] the range a
    generator may scale to. up / front: the signed axes of the *source file* that are
    up and front (glTF: "+y", "+z"); loading turns them into +Z and -Y.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str = Field(min_length=1)
    file: str = Field(min_length=1)
    label: str = Field(min_length=1)
    synonyms: tuple[str, ...] = ()
    category: str = Field(min_length=1)
    placement: Placement
    furniture: bool = True
    rooms: tuple[str, ...] = ()
    size: Size
    size_min: Size
    size_max: Size
    up: str = "+y"
    front: str = "+z"

    @field_validator("label", "category")
    @classmethod
    def _lower(cls, v: str) -> str:
        return " ".join(v.lower().split())

    @field_validator("synonyms", "rooms")
    @classmethod
    def _lower_all(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(" ".join(s.lower().split()) for s in v)

    @field_validator("up", "front")
    @classmethod
    def _axis(cls, v: str) -> str:
        return canonical_axis(v)

    @model_validator(mode="after")
    def _consistent(self) -> AssetEntry:
        rotation_to_local(self.up, self.front)  # raises when front is parallel to up
        for lo, typ, hi in zip(self.size_min, self.size, self.size_max):
            if not 0.0 < lo <= typ <= hi:
                raise ValueError("need 0 < size_min <= size <= size_max on every axis")
        return self


class Catalogue(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    format: Literal["pano3d-asset-catalogue"]
    version: Literal[1]
    name: str = ""
    license: str = ""
    attribution: str = ""
    assets: tuple[AssetEntry, ...]

    @model_validator(mode="after")
    def _unique_ids(self) -> Catalogue:
        ids = [a.id for a in self.assets]
        duplicates = sorted({i for i in ids if ids.count(i) > 1})
        if duplicates:
            raise ValueError(f"duplicate asset ids: {', '.join(duplicates)}")
        return self


def read_catalogue(folder: Path) -> Catalogue:
    """Parse and validate folder/catalogue.json; every entry's file must exist in folder."""
    path = folder / CATALOGUE_FILE
    if not path.is_file():
        raise Pano3DError(f"{folder} has no {CATALOGUE_FILE}; see docs/assets.md for the format")
    try:
        catalogue = Catalogue.model_validate(json.loads(path.read_text(encoding="utf-8")))
    except json.JSONDecodeError as exc:
        raise Pano3DError(f"{path} is not valid JSON: {exc}") from exc
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()[:5])
        raise Pano3DError(f"{path} does not follow the catalogue format (docs/assets.md): {problems}") from exc
    missing = [a.file for a in catalogue.assets if not (folder / a.file).is_file()]
    if missing:
        raise Pano3DError(f"{path} lists files that are not in {folder}: {', '.join(missing[:10])}")
    return catalogue
