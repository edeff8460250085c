"""Typical real-world sizes per label: the bounds every placed object is kept within.

Each row of `TABLE` gives a label's placement kind and the range of its width
(across its front), depth (front to back) and height, in metres, for objects found
in homes and offices (not the extremes of a furniture catalogue). The catalogue of
the shipped asset library adds its own labels and synonyms: a catalogue label's
range is the union of its row (when it has one) and its assets' [size_min, size_max],
so every object of the synthetic rooms lies in its label's range.

Horizontal sides are compared without regard to which is width and which is depth
(a square-ish nightstand, a depth-lift whose axes follow the view): the longer
horizontal side must lie in the longer of the two ranges, the shorter in the shorter.

`HARD_FACTOR`: the alignment keeps every side within [lo / HARD_FACTOR, hi *
HARD_FACTOR]; inside that the label's typical size is a soft prior. The real-photo
benchmark checks the same bound.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache

import numpy as np

#: The hard bound is the range itself, widened by this factor on both ends (a 1.05
#: tolerance for the catalogue's rounding and a box's measurement, not a second range).
HARD_FACTOR = 1.05

#: Relative slack of the check against a box measured from a mesh's float32 vertices.
ROUNDING = 1e-3

Span = tuple[float, float]

#: label: (placement, width (lo, hi), depth (lo, hi), height (lo, hi), synonyms).
#: placement: floor, against-wall, on-top-of, wall-mounted, ceiling, or None (either).
TABLE: dict[str, tuple[str | None, Span, Span, Span, tuple[str, ...]]] = {
    "bed": ("against-wall", (0.9, 2.2), (1.9, 2.4), (0.3, 1.4), ("double bed", "queen bed", "king bed")),
    "single bed": ("against-wall", (0.8, 1.3), (1.8, 2.2), (0.3, 1.3), ("twin bed",)),
    "bunk bed": ("against-wall", (0.8, 1.5), (1.8, 2.5), (1.3, 2.0), ()),
    "wardrobe": ("against-wall", (0.5, 2.6), (0.4, 0.8), (1.4, 2.6), ("closet", "armoire")),
    "dresser": ("against-wall", (0.5, 2.0), (0.35, 0.65), (0.6, 1.5), ("chest of drawers", "chest")),
    "cabinet": ("against-wall", (0.3, 2.4), (0.25, 0.8), (0.3, 2.4), ("storage cabinet", "cupboard unit")),
    "filing cabinet": ("against-wall", (0.3, 1.0), (0.4, 0.8), (0.5, 1.6), ("file cabinet", "drawer cabinet")),
    "bookcase": ("against-wall", (0.3, 2.4), (0.2, 0.6), (0.6, 2.5), ("bookshelf",)),
    "shelving unit": ("against-wall", (0.3, 2.4), (0.2, 0.7), (0.3, 2.5), ("shelf", "shelves")),
    "tv cabinet": ("against-wall", (0.6, 2.6), (0.3, 0.65), (0.3, 1.0), ("tv stand", "media console")),
    "nightstand": ("against-wall", (0.3, 0.75), (0.28, 0.6), (0.35, 0.8), ("bedside table",)),
    "desk": ("against-wall", (0.7, 2.2), (0.45, 1.0), (0.65, 0.85), ("office desk", "computer desk")),
    "table": ("floor", (0.4, 2.8), (0.4, 1.3), (0.35, 0.95), ()),
    "dining table": ("floor", (0.7, 2.8), (0.7, 1.3), (0.65, 0.85), ()),
    "coffee table": ("floor", (0.45, 1.5), (0.4, 1.0), (0.25, 0.55), ()),
    "side table": ("floor", (0.3, 0.8), (0.3, 0.8), (0.35, 0.8), ("end table",)),
    "console table": ("against-wall", (0.6, 1.9), (0.25, 0.55), (0.6, 0.95), ()),
    "chair": ("floor", (0.35, 0.75), (0.35, 0.75), (0.65, 1.15), ()),
    "dining chair": ("floor", (0.35, 0.65), (0.38, 0.7), (0.7, 1.15), ()),
    "office chair": ("floor", (0.45, 0.8), (0.45, 0.8), (0.75, 1.35), ("desk chair", "swivel chair")),
    "armchair": ("floor", (0.6, 1.25), (0.6, 1.05), (0.6, 1.15), ()),
    "stool": ("floor", (0.25, 0.55), (0.25, 0.55), (0.35, 0.9), ()),
    "bench": ("floor", (0.6, 2.2), (0.25, 0.7), (0.35, 1.1), ()),
    "sofa": ("floor", (1.3, 3.2), (0.7, 1.15), (0.6, 1.05), ("couch",)),
    "loveseat": ("floor", (1.1, 1.8), (0.7, 1.05), (0.6, 1.0), ()),
    "ottoman": ("floor", (0.35, 1.1), (0.35, 1.1), (0.3, 0.55), ()),
    "television": ("on-top-of", (0.4, 2.0), (0.03, 0.5), (0.25, 1.2), ("tv",)),
    "wall tv": ("wall-mounted", (0.5, 2.0), (0.02, 0.15), (0.3, 1.2), ("wall mounted tv", "mounted tv")),
    "computer monitor": ("on-top-of", (0.3, 0.95), (0.04, 0.3), (0.2, 0.6), ()),
    "bathtub": ("against-wall", (1.2, 1.95), (0.6, 1.0), (0.35, 0.7), ()),
    "vanity": ("against-wall", (0.4, 2.2), (0.35, 0.7), (0.5, 1.0), ("sink cabinet",)),
    "sink": ("against-wall", (0.35, 0.9), (0.3, 0.65), (0.12, 1.0), ()),
    "toilet": ("against-wall", (0.33, 0.6), (0.45, 0.85), (0.35, 0.9), ()),
    "trash can": ("floor", (0.15, 0.6), (0.15, 0.6), (0.2, 1.0), ("trash bin",)),
    "mirror": ("wall-mounted", (0.25, 2.0), (0.01, 0.12), (0.3, 1.9), ("wall mirror",)),
    "picture": (
        "wall-mounted",
        (0.12, 2.0),
        (0.01, 0.08),
        (0.12, 1.5),
        ("painting", "poster", "picture frame", "frame", "artwork", "photo"),
    ),
    "clock": ("wall-mounted", (0.15, 0.7), (0.02, 0.12), (0.15, 0.7), ("wall clock",)),
    "whiteboard": ("wall-mounted", (0.5, 2.5), (0.01, 0.1), (0.4, 1.3), ("blackboard", "board")),
    "radiator": ("wall-mounted", (0.35, 2.2), (0.04, 0.3), (0.25, 1.0), ("heater",)),
    "curtain": ("wall-mounted", (0.4, 4.0), (0.02, 0.3), (0.8, 3.0), ("curtains", "drapes")),
    "window": ("wall-mounted", (0.4, 3.5), (0.02, 0.3), (0.4, 2.5), ()),
    "door": ("against-wall", (0.6, 1.25), (0.02, 0.3), (1.9, 2.5), ()),
    "wall cabinet": ("wall-mounted", (0.3, 1.8), (0.2, 0.45), (0.3, 1.0), ("upper cabinet",)),
    "fridge": ("against-wall", (0.5, 1.0), (0.5, 0.85), (0.8, 2.05), ("refrigerator",)),
    "stove": ("against-wall", (0.5, 1.0), (0.5, 0.75), (0.8, 1.0), ("oven", "cooker")),
    "washing machine": ("against-wall", (0.55, 0.75), (0.45, 0.75), (0.8, 0.95), ("washer",)),
    "microwave": ("on-top-of", (0.4, 0.65), (0.28, 0.5), (0.22, 0.4), ()),
    "backpack": ("floor", (0.22, 0.5), (0.1, 0.4), (0.3, 0.65), ("rucksack", "school bag", "bag")),
    "suitcase": ("floor", (0.3, 0.85), (0.18, 0.4), (0.45, 0.85), ("luggage",)),
    "box": ("floor", (0.15, 0.9), (0.15, 0.8), (0.1, 0.8), ("cardboard box", "storage box", "carton", "crate")),
    "storage container": (
        "floor",
        (0.25, 0.9),
        (0.2, 0.65),
        (0.12, 0.8),
        ("container", "storage bin", "tote", "plastic box"),
    ),
    "basket": ("floor", (0.2, 0.7), (0.2, 0.6), (0.15, 0.7), ("laundry basket", "hamper")),
    "plant": ("floor", (0.12, 1.3), (0.12, 1.3), (0.15, 2.3), ("potted plant", "houseplant", "flower")),
    "lamp": (None, (0.12, 0.7), (0.12, 0.7), (0.2, 2.0), ()),
    "floor lamp": ("floor", (0.2, 0.7), (0.2, 0.7), (1.1, 2.0), ()),
    "table lamp": ("on-top-of", (0.12, 0.55), (0.12, 0.55), (0.2, 0.85), ("desk lamp", "bedside lamp")),
    "printer": ("on-top-of", (0.3, 0.7), (0.25, 0.65), (0.12, 0.6), ()),
    "fireplace": ("against-wall", (0.6, 2.2), (0.2, 0.9), (0.6, 1.6), ()),
    "fan": (None, (0.25, 0.7), (0.2, 0.6), (0.3, 1.5), ("standing fan", "desk fan")),
    "rug": ("floor", (0.5, 4.5), (0.4, 3.5), (0.003, 0.04), ("carpet",)),
    "pillow": ("on-top-of", (0.3, 0.95), (0.08, 0.7), (0.08, 0.6), ("cushion",)),
    "towel": ("wall-mounted", (0.2, 1.0), (0.02, 0.2), (0.2, 1.2), ()),
}


@dataclass(frozen=True)
class SizeRange:
    """A label's sizes: typical (3,) and lo, hi (3,) as (width, depth, height) metres,
    placement kind (or None), and where it came from ("table", "catalogue", both)."""

    label: str
    typical: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    placement: str | None
    source: str

    def horizontal(self) -> tuple[Span, Span]:
        """((lo, hi) of the longer horizontal side, (lo, hi) of the shorter one)."""
        major = (max(self.lo[0], self.lo[1]), max(self.hi[0], self.hi[1]))
        minor = (min(self.lo[0], self.lo[1]), min(self.hi[0], self.hi[1]))
        return major, minor

    def bounds_for(self, extents: np.ndarray, factor: float = HARD_FACTOR) -> tuple[np.ndarray, np.ndarray]:
        """(lo (3,), hi (3,)) for a box whose sides are extents (3,) along its own x, y, z:
        its longer horizontal side gets the longer range (module docstring)."""
        major, minor = self.horizontal()
        x_major = float(extents[0]) >= float(extents[1])
        xs, ys = (major, minor) if x_major else (minor, major)
        lo = np.array([xs[0], ys[0], self.lo[2]]) / factor
        hi = np.array([xs[1], ys[1], self.hi[2]]) * factor
        return lo, hi

    def violations(self, extents: np.ndarray, factor: float = HARD_FACTOR) -> list[str]:
        """Which sides of a box with sides extents (3,) (own x, y, z) are outside the
        bound, in words ([] when it fits)."""
        lo, hi = self.bounds_for(extents, factor)
        names = ("width", "depth", "height")
        out = []
        for k in range(3):
            e = float(extents[k])
            if e < lo[k] * (1 - ROUNDING) or e > hi[k] * (1 + ROUNDING):
                out.append(f"{names[k]} {e:.2f} m outside {lo[k]:.2f}-{hi[k]:.2f} m")
        return out


def key(text: str) -> str:
    """Case, hyphen, underscore and whitespace insensitive form of a label."""
    return " ".join(re.sub(r"[-_]", " ", text.lower()).split())


@cache
def _catalogue_ranges() -> dict[str, SizeRange]:
    """Per catalogue label: the typical size (median over its assets) and the union
    of their [size_min, size_max]."""
    from pipeline.assets import AssetLibrary

    lib = AssetLibrary.default()
    groups: dict[str, list] = {}
    for asset_id in lib.ids():
        e = lib.entry(asset_id)
        groups.setdefault(key(e.label), []).append(e)
    out = {}
    for label, entries in groups.items():
        size = np.median([e.size for e in entries], axis=0)
        lo = np.min([e.size_min for e in entries], axis=0)
        hi = np.max([e.size_max for e in entries], axis=0)
        out[label] = SizeRange(label, size, lo, hi, entries[0].placement, "catalogue")
    return out


@cache
def _catalogue_synonyms() -> dict[str, str]:
    from pipeline.assets import AssetLibrary

    lib = AssetLibrary.default()
    out: dict[str, str] = {}
    for asset_id in lib.ids():
        e = lib.entry(asset_id)
        for s in e.synonyms:
            out.setdefault(key(s), key(e.label))
    return out


def _row(label: str) -> SizeRange:
    placement, w, d, h, _ = TABLE[label]
    lo, hi = np.array([w[0], d[0], h[0]]), np.array([w[1], d[1], h[1]])
    return SizeRange(label, np.sqrt(lo * hi), lo, hi, placement, "table")


@cache
def size_table() -> dict[str, SizeRange]:
    """Every label with a range: the table's rows and the catalogue's labels (merged)."""
    out = {label: _row(label) for label in TABLE}
    for label, cat in _catalogue_ranges().items():
        row = out.get(label)
        if row is None:
            out[label] = cat
        else:
            out[label] = SizeRange(
                label,
                cat.typical,
                np.minimum(row.lo, cat.lo),
                np.maximum(row.hi, cat.hi),
                row.placement or cat.placement,
                "table + catalogue",
            )
    return dict(sorted(out.items()))


@cache
def _synonyms() -> dict[str, str]:
    """synonym -> label: the table's synonyms first, then the catalogue's."""
    out = {key(s): label for label, row in TABLE.items() for s in row[4]}
    for s, label in _catalogue_synonyms().items():
        out.setdefault(s, label)
    return out


def size_range(label: str) -> SizeRange | None:
    """The SizeRange of a label: by name, by synonym, then by its trailing words
    ("big wooden box" -> "wooden box" -> "box"); None when nothing matches."""
    table, synonyms = size_table(), _synonyms()
    words = key(label).split()
    for start in range(len(words)):
        k = " ".join(words[start:])
        if k in table:
            return table[k]
        if k in synonyms and synonyms[k] in table:
            return table[synonyms[k]]
    return None


def placement_of(label: str) -> str | None:
    """The label's placement kind, or None when unknown."""
    r = size_range(label)
    return None if r is None else r.placement


def typical_size(label: str) -> np.ndarray | None:
    """(3,) typical (width, depth, height) metres of a label, or None."""
    r = size_range(label)
    return None if r is None else r.typical.copy()


def markdown_table() -> str:
    """The table as Markdown (docs/backends.md holds it; a test keeps the two equal)."""
    lines = [
        "| label | placement | width m | depth m | height m | typical w x d x h m | from |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, r in size_table().items():
        spans = " | ".join(f"{r.lo[k]:.2f}-{r.hi[k]:.2f}" for k in range(3))
        t = " x ".join(f"{v:.2f}" for v in r.typical)
        lines.append(f"| {label} | {r.placement or 'any'} | {spans} | {t} | {r.source} |")
    return "\n".join(lines)
