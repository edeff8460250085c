"""Per-object warnings and the scene summary: what makes a result doubtful, in words.

Per placed object (`ObjectResult.warnings`), from the checks of
`pipeline.physics.checks` (run after the export stage has re-rendered the silhouettes):

- "invisible from the camera": its re-rendered silhouette overlaps its mask by less
  than IoU 0.3 (hidden behind the room's walls or another object, or placed elsewhere);
- "outside the room": its box leaves the room layout;
- "size outside its range": a side outside its label's bound (or "no size range" for a
  label the size table does not know);
- "floating": it rests on nothing;
- "weak match": its shape is a stand-in: a box proxy at its label's typical size (the
  library has no asset of its kind), a library asset of another kind than its label
  (for a label the size table does not know either), or a depth-lift of the visible
  surface.

Scene warnings (`SceneResult.warnings`, after the inputs' and stages' own, such as a
layout fallback): one line naming the doubtful objects and, when the room is the box
fallback, that the room's walls are not measured.
"""

from __future__ import annotations

from pipeline.generators.proxy import SOURCE as PROXY
from pipeline.physics.checks import scene_checks
from pipeline.scene import ObjectResult, SceneResult


def match_of(obj: ObjectResult) -> dict | None:
    """{"kind": what the shape is (the library asset's label, "depth-lift", or the
    generator's source), "score": the generator's score, "stand_in": whether the kind
    is not the label's} of an object with an asset, else None."""
    from pipeline.assets import AssetLibrary
    from pipeline.generators.base import HINT_ASSET_ID
    from pipeline.stages.align import stand_in

    if obj.asset is None:
        return None
    source = obj.asset.source
    asset_id = obj.asset.hints.get(HINT_ASSET_ID) or (
        source.split(":", 1)[1] if source.startswith("library:") else None
    )
    lib = AssetLibrary.default()
    if asset_id is not None and asset_id in lib.ids():
        kind = lib.entry(asset_id).label
    else:
        kind = source.split(":", 1)[0]
    return {"kind": kind, "score": float(obj.asset.score), "stand_in": bool(stand_in(obj, lib))}


def weak_match(obj: ObjectResult) -> str | None:
    """Why the object's shape is doubtful, or None."""
    from pipeline.assets import AssetLibrary
    from pipeline.generators.base import HINT_ASSET_ID
    from pipeline.stages.align import stand_in

    if obj.asset is None:
        return None
    if obj.asset.source.startswith("depth-lift"):
        return "weak match: its shape is a depth-lift of the visible surface"
    if obj.asset.source == PROXY:
        return (
            f"weak match: the library has no {obj.label!r}; a box at its typical size, coloured from the "
            "photo, stands in"
        )
    lib = AssetLibrary.default()
    if stand_in(obj, lib):
        entry = lib.entry(obj.asset.hints[HINT_ASSET_ID])
        return (
            f"weak match: the library has no {obj.label!r} that fits; a {entry.label!r} stands in "
            f"(score {obj.asset.score:.2f})"
        )
    return None


def diagnose(result: SceneResult) -> list[str]:
    """Set every placed object's `warnings` (module docstring) and return the scene's
    summary lines (also appended to result.warnings)."""
    layout = result.background.layout
    checks = {c.name: c for c in scene_checks(result.objects, layout, result.camera_height)}
    doubtful = []
    for obj in result.objects:
        if obj.status != "placed":
            continue
        c = checks[obj.name]
        obj.warnings = list(c.reasons)
        if c.size is None:
            obj.warnings.append(f"no size range for the label {obj.label!r}: its size is unchecked")
        obj.support = c.support  # what the final box rests on (physics decided, then settled)
        weak = weak_match(obj)
        if weak:
            obj.warnings.append(weak)
        if obj.warnings:
            doubtful.append(f"{obj.name} ({'; '.join(w.split(':')[0] for w in obj.warnings)})")
    lines = []
    if doubtful:
        placed = sum(o.status == "placed" for o in result.objects)
        lines.append(f"{len(doubtful)} of {placed} placed objects are doubtful: " + ", ".join(doubtful))
    if layout is not None and layout.source == "box":
        lines.append("the room is the box fallback around the camera and the objects: its walls are not measured")
    result.warnings.extend(w for w in lines if w not in result.warnings)  # exporting twice adds nothing
    return lines
