"""Furniture placement for synthetic rooms.

One engine serves both random rooms and text prompts: it takes a list of labels and
places each by its catalogue placement kind and a few relations between labels (a
nightstand beside the bed, a coffee table in front of the sofa, the TV cabinet on the
opposite wall, chairs at the desk or around the table, small things on top of
furniture). Yaws follow the walls plus a little noise; footprints never interpenetrate
(two objects conflict when their footprints intersect and their height ranges
overlap), every object keeps at least 0.6 m from the camera.

All geometry is in the world frame (camera at the origin, +Z up).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from shapely import affinity
from shapely.geometry import Point, Polygon, box

from pipeline.assets import AssetLibrary
from pipeline.geometry.transforms import affine_from_rts, yaw_matrix
from pipeline.synth.room import Room
from pipeline.synth.room_types import ROOM_TYPES

#: Labels requested for random rooms, in placement priority order: (label, probability).
ROOM_TEMPLATES: dict[str, list[tuple[str, float]]] = {
    "bedroom": [
        ("bed", 1.0),
        ("nightstand", 0.9),
        ("nightstand", 0.7),
        ("wardrobe", 0.7),
        ("table lamp", 0.6),
        ("desk", 0.4),
        ("office chair", 0.4),
        ("floor lamp", 0.4),
        ("potted plant", 0.4),
        ("bookcase", 0.4),
        ("television", 0.2),
        ("ottoman", 0.2),
        ("coat rack", 0.2),
    ],
    "living room": [
        ("sofa", 1.0),
        ("coffee table", 0.9),
        ("tv cabinet", 0.8),
        ("television", 0.8),
        ("armchair", 0.7),
        ("armchair", 0.4),
        ("floor lamp", 0.5),
        ("bookcase", 0.5),
        ("potted plant", 0.5),
        ("speaker", 0.3),
        ("console table", 0.3),
        ("small plant", 0.3),
    ],
    "office": [
        ("desk", 1.0),
        ("office chair", 1.0),
        ("computer monitor", 0.8),
        ("bookcase", 0.7),
        ("bookcase", 0.4),
        ("potted plant", 0.5),
        ("floor lamp", 0.4),
        ("trash can", 0.4),
        ("shelving unit", 0.4),
        ("desk", 0.3),
        ("office chair", 0.3),
        ("coat rack", 0.2),
    ],
    "dining room": [
        ("dining table", 1.0),
        ("dining chair", 1.0),
        ("dining chair", 1.0),
        ("dining chair", 0.8),
        ("dining chair", 0.8),
        ("console table", 0.5),
        ("potted plant", 0.5),
        ("table lamp", 0.3),
        ("bench", 0.3),
        ("shelving unit", 0.3),
        ("dining chair", 0.3),
        ("dining chair", 0.3),
    ],
    "kitchen": [
        ("fridge", 1.0),
        ("stove", 0.9),
        ("kitchen sink", 0.9),
        ("kitchen cabinet", 0.9),
        ("kitchen cabinet", 0.6),
        ("dining table", 0.5),
        ("dining chair", 0.5),
        ("dining chair", 0.5),
        ("microwave", 0.5),
        ("range hood", 0.4),
        ("kitchen island", 0.3),
        ("bar stool", 0.3),
        ("trash can", 0.3),
        ("coffee machine", 0.3),
    ],
    "bathroom": [
        ("toilet", 1.0),
        ("sink", 0.9),
        ("bathtub", 0.7),
        ("shower", 0.4),
        ("mirror", 0.6),
        ("washing machine", 0.4),
        ("trash can", 0.4),
        ("bathroom cabinet", 0.3),
        ("small plant", 0.2),
    ],
}
assert tuple(ROOM_TEMPLATES) == ROOM_TYPES, "templates must cover exactly the room types of room_types.py"

#: Supports tried in order for things that stand on top of other furniture.
SUPPORTS: dict[str, tuple[str, ...]] = {
    "television": ("tv cabinet", "console table", "desk", "shelving unit"),
    "table lamp": ("nightstand", "console table", "desk"),
    "computer monitor": ("desk", "corner desk"),
    "laptop": ("desk", "corner desk", "coffee table", "dining table"),
    "keyboard": ("desk", "corner desk"),
    "microwave": ("kitchen cabinet", "kitchen island"),
    "coffee machine": ("kitchen cabinet", "kitchen island"),
    "toaster": ("kitchen cabinet", "kitchen island"),
    "blender": ("kitchen cabinet", "kitchen island"),
    "small plant": ("console table", "nightstand", "shelving unit", "coffee table", "desk", "kitchen cabinet"),
    "books": ("coffee table", "nightstand", "desk", "console table"),
    "radio": ("nightstand", "console table", "kitchen cabinet", "desk"),
    "speaker": ("tv cabinet", "console table", "desk"),
}
#: Wall-mounted things and what they hang above, if present.
ABOVE: dict[str, tuple[str, ...]] = {
    "mirror": ("sink", "vanity"),
    "range hood": ("stove",),
    "wall cabinet": ("kitchen cabinet", "kitchen sink"),
    "bathroom cabinet": ("sink", "vanity"),
}

CAMERA_CLEARANCE = 0.6
_TRIES = 60


@dataclass
class Placed:
    """One placed object. T (4,4) maps the asset's local-frame mesh into the world."""

    name: str
    asset: str
    label: str
    T: np.ndarray
    centre: np.ndarray  # (3,) world box centre
    extents: np.ndarray  # (3,) metric box size along the object's own axes
    yaw: float  # radians about +Z
    footprint: Polygon
    support: str | None = None

    @property
    def z0(self) -> float:
        return float(self.centre[2] - self.extents[2] / 2)

    @property
    def z1(self) -> float:
        return float(self.centre[2] + self.extents[2] / 2)

    @property
    def front(self) -> np.ndarray:
        """(2,) world x-y direction the object faces (local -Y)."""
        return np.array([math.sin(self.yaw), -math.cos(self.yaw)])


def _footprint(cx: float, cy: float, ex: float, ey: float, yaw: float) -> Polygon:
    return affinity.rotate(
        box(cx - ex / 2, cy - ey / 2, cx + ex / 2, cy + ey / 2), yaw, origin=(cx, cy), use_radians=True
    )


def yaw_facing(direction: np.ndarray) -> float:
    """Yaw that turns the local front (-Y) to the world x-y `direction`."""
    return math.atan2(direction[0], -direction[1])


class LayoutEngine:
    """Places labelled assets into a room, one at a time, without collisions."""

    def __init__(self, room: Room, library: AssetLibrary, rng: np.random.Generator, keep_out: Sequence[Polygon] = ()):
        self.room = room
        self.lib = library
        self.rng = rng
        self.inside = room.shape.buffer(-0.02)
        self.placed: list[Placed] = []
        self.keep_out = list(keep_out)
        self._counts: dict[str, int] = {}
        self._local_extents: dict[str, np.ndarray] = {}

    # -- asset choice and size ---------------------------------------------------------

    def _candidates(self, label: str) -> list[str]:
        ids = [i for i in self.lib.find(label) if self.lib.entry(i).label == label and self.lib.entry(i).furniture]
        return ids or [i for i in self.lib.find(label) if self.lib.entry(i).furniture]

    def _extents(self, asset: str) -> np.ndarray:
        if asset not in self._local_extents:
            self._local_extents[asset] = np.asarray(self.lib.load(asset).extents, dtype=np.float64)
        return self._local_extents[asset]

    def _scale(self, asset: str) -> float:
        """Uniform metric scale: the catalogue's typical size, jittered within its range."""
        e = self.lib.entry(asset)
        typical = float(max(e.size))
        lo, hi = float(max(e.size_min)), float(max(e.size_max))
        return float(np.clip(typical * self.rng.uniform(0.92, 1.08), lo, hi))

    # -- validity ----------------------------------------------------------------------

    def _ok(self, fp: Polygon, z0: float, z1: float, ignore: Placed | None = None) -> bool:
        if not self.inside.contains(fp):
            return False
        if fp.distance(Point(0.0, 0.0)) < CAMERA_CLEARANCE:
            return False
        if z0 < self.room.floor_z + 0.3 and any(fp.intersects(k) for k in self.keep_out):
            return False
        for p in self.placed:
            if p is ignore:
                continue
            if fp.intersects(p.footprint.buffer(0.03)) and z0 < p.z1 - 1e-6 and p.z0 < z1 - 1e-6:
                return False
        return True

    def _commit(
        self,
        asset: str,
        label: str,
        s: float,
        cx: float,
        cy: float,
        z0: float,
        yaw: float,
        support: Placed | None = None,
    ) -> Placed:
        ext = self._extents(asset) * s
        centre = np.array([cx, cy, z0 + ext[2] / 2])
        T = affine_from_rts(yaw_matrix(yaw), centre, s)
        n = self._counts.get(label, 0)
        self._counts[label] = n + 1
        name = f"{label.replace(' ', '_')}_{n}"
        p = Placed(
            name,
            asset,
            label,
            T,
            centre,
            ext,
            yaw,
            _footprint(cx, cy, ext[0], ext[1], yaw),
            support.name if support else None,
        )
        self.placed.append(p)
        return p

    def _noise(self) -> float:
        return math.radians(float(self.rng.normal(0.0, 2.0)))

    # -- placement strategies ----------------------------------------------------------

    def _against_wall(self, asset, label, s, z0=None, wall=None, along=None) -> Placed | None:
        ext = self._extents(asset) * s
        walls = self.room.walls()
        floor = self.room.floor_z if z0 is None else z0
        for _ in range(_TRIES):
            wi = int(self.rng.integers(len(walls))) if wall is None else wall
            a, b, n = walls[wi]
            L = float(np.linalg.norm(b - a))
            if L < ext[0] + 0.1:
                if wall is not None:
                    return None
                continue
            d = (b - a) / L
            u = float(self.rng.uniform(ext[0] / 2 + 0.05, L - ext[0] / 2 - 0.05)) if along is None else along
            noise = self._noise()
            # the yaw noise swings the back corners towards the wall; keep them clear
            c = a + d * u + n * (ext[1] / 2 + 0.04 + ext[0] / 2 * abs(math.sin(noise)))
            yaw = yaw_facing(n) + noise
            fp = _footprint(c[0], c[1], ext[0], ext[1], yaw)
            if self._ok(fp, floor, floor + ext[2]):
                return self._commit(asset, label, s, c[0], c[1], floor, yaw)
            if along is not None:
                return None
        return None

    def _free(self, asset, label, s, z0=None, facing: Placed | None = None) -> Placed | None:
        ext = self._extents(asset) * s
        region = self.inside.buffer(-0.3)
        if region.is_empty:
            return None
        x0, y0, x1, y1 = region.bounds
        floor = self.room.floor_z if z0 is None else z0
        for _ in range(_TRIES):
            c = self.rng.uniform([x0, y0], [x1, y1])
            if not region.contains(Point(c)):
                continue
            if facing is not None:
                yaw = yaw_facing(facing.centre[:2] - c) + self._noise()
            else:
                yaw = float(self.rng.integers(4)) * math.pi / 2 + self._noise()
            fp = _footprint(c[0], c[1], ext[0], ext[1], yaw)
            if self._ok(fp, floor, floor + ext[2]):
                return self._commit(asset, label, s, c[0], c[1], floor, yaw)
        return None

    def _beside(self, asset, label, s, anchor: Placed) -> Placed | None:
        """Against the anchor's wall, left or right of it (nightstands)."""
        ext = self._extents(asset) * s
        back = -anchor.front
        side = np.array([-anchor.front[1], anchor.front[0]])
        for sign in self.rng.permutation([-1.0, 1.0]):
            off = sign * (anchor.extents[0] / 2 + ext[0] / 2 + 0.06)
            wall_point = anchor.centre[:2] + back * (anchor.extents[1] / 2)
            c = wall_point + side * off - back * (ext[1] / 2 + 0.03)
            yaw = anchor.yaw + self._noise()
            fp = _footprint(c[0], c[1], ext[0], ext[1], yaw)
            if self._ok(fp, self.room.floor_z, self.room.floor_z + ext[2]):
                return self._commit(asset, label, s, c[0], c[1], self.room.floor_z, yaw)
        return None

    def _in_front(self, asset, label, s, anchor: Placed, gap: float, face_anchor: bool) -> Placed | None:
        ext = self._extents(asset) * s
        for g in (gap, gap + 0.15, gap + 0.3):
            c = anchor.centre[:2] + anchor.front * (anchor.extents[1] / 2 + g + ext[1] / 2)
            yaw = (anchor.yaw + math.pi if face_anchor else anchor.yaw) + self._noise()
            fp = _footprint(c[0], c[1], ext[0], ext[1], yaw)
            if self._ok(fp, self.room.floor_z, self.room.floor_z + ext[2]):
                return self._commit(asset, label, s, c[0], c[1], self.room.floor_z, yaw)
        return None

    def _opposite_wall(self, asset, label, s, anchor: Placed) -> Placed | None:
        walls = self.room.walls()
        best = None
        for wi, (a, b, n) in enumerate(walls):
            if float(n @ anchor.front) < -0.9:
                d = (b - a) / np.linalg.norm(b - a)
                u = float((anchor.centre[:2] - a) @ d)
                dist = float((anchor.centre[:2] - a) @ n)
                if 0 < u < np.linalg.norm(b - a) and (best is None or dist < best[0]):
                    best = (dist, wi, u)
        if best is None:
            return None
        return self._against_wall(asset, label, s, wall=best[1], along=best[2])

    def _around_table(self, asset, label, s, table: Placed) -> Placed | None:
        ext = self._extents(asset) * s
        R = yaw_matrix(table.yaw)[:2, :2]
        hx, hy = table.extents[0] / 2, table.extents[1] / 2
        seats = []
        for t in (-0.25, 0.25, 0.0):
            seats += [np.array([t * 2 * hx, -(hy + ext[1] / 2 + 0.05)]), np.array([t * 2 * hx, hy + ext[1] / 2 + 0.05])]
        seats += [np.array([-(hx + ext[1] / 2 + 0.05), 0.0]), np.array([hx + ext[1] / 2 + 0.05, 0.0])]
        for off in seats:
            c = table.centre[:2] + R @ off
            yaw = yaw_facing(table.centre[:2] - c) + self._noise()
            fp = _footprint(c[0], c[1], ext[0], ext[1], yaw)
            if self._ok(fp, self.room.floor_z, self.room.floor_z + ext[2]):
                return self._commit(asset, label, s, c[0], c[1], self.room.floor_z, yaw)
        return None

    def _on_top(self, asset, label, s, support: Placed) -> Placed | None:
        ext = self._extents(asset) * s
        if ext[0] > support.extents[0] or ext[1] > support.extents[1]:
            return None
        R = yaw_matrix(support.yaw)[:2, :2]
        for _ in range(10):
            off = self.rng.uniform(-1, 1, 2) * (support.extents[:2] - ext[:2]) / 2 * 0.8
            c = support.centre[:2] + R @ off
            yaw = support.yaw + self._noise()
            fp = _footprint(c[0], c[1], ext[0], ext[1], yaw)
            if self._ok(fp, support.z1, support.z1 + ext[2]):
                return self._commit(asset, label, s, c[0], c[1], support.z1, yaw, support=support)
        return None

    def _wall_mounted(self, asset, label, s, above: Placed | None) -> Placed | None:
        ext = self._extents(asset) * s
        if above is not None:
            z0 = max(above.z1 + 0.25, self.room.floor_z + 1.2)
            if z0 + ext[2] < self.room.ceiling_z - 0.05:
                back = -above.front
                wall_point = above.centre[:2] + back * (above.extents[1] / 2)
                c = wall_point - back * (ext[1] / 2 + 0.02)
                fp = _footprint(c[0], c[1], ext[0], ext[1], above.yaw)
                if self._ok(fp, z0, z0 + ext[2]):
                    return self._commit(asset, label, s, c[0], c[1], z0, above.yaw)
        z0 = self.room.floor_z + float(self.rng.uniform(1.1, 1.5))
        z0 = min(z0, self.room.ceiling_z - ext[2] - 0.1)
        return self._against_wall(asset, label, s, z0=z0)

    def _ceiling(self, asset, label, s) -> Placed | None:
        ext = self._extents(asset) * s
        return self._free(asset, label, s, z0=self.room.ceiling_z - ext[2])

    # -- the public entry point --------------------------------------------------------

    def _find(self, labels: tuple[str, ...], free_side=False) -> Placed | None:
        for want in labels:
            for p in self.placed:
                if p.label == want:
                    return p
        return None

    def place(self, label: str) -> Placed | None:
        """Place one asset with this label; None when it does not fit (or no asset has it)."""
        ids = self._candidates(label)
        if not ids:
            return None
        asset = ids[int(self.rng.integers(len(ids)))]
        entry = self.lib.entry(asset)
        s = self._scale(asset)
        kind = entry.placement
        if label in SUPPORTS or kind == "on-top-of":
            for sup_label in SUPPORTS.get(label, ("console table", "nightstand", "desk")):
                for sup in [p for p in self.placed if p.label == sup_label]:
                    got = self._on_top(asset, label, s, sup)
                    if got:
                        return got
            if label == "television":
                return self._wall_mounted(asset, label, s, None)
            return self._against_wall(asset, label, s) if kind == "on-top-of" else self._by_kind(asset, label, s, kind)
        if label == "nightstand":
            bed = self._find(("bed", "single bed", "bunk bed"))
            if bed is not None:
                got = self._beside(asset, label, s, bed)
                if got:
                    return got
        if label == "coffee table":
            sofa = self._find(("sofa", "loveseat", "corner sofa", "chaise sofa"))
            if sofa is not None:
                got = self._in_front(asset, label, s, sofa, gap=0.4, face_anchor=False)
                if got:
                    return got
        if label == "tv cabinet":
            sofa = self._find(("sofa", "loveseat", "chaise sofa"))
            if sofa is not None:
                got = self._opposite_wall(asset, label, s, sofa)
                if got:
                    return got
        if label in ("armchair", "recliner", "ottoman"):
            focus = self._find(("coffee table", "sofa", "tv cabinet"))
            if focus is not None:
                got = self._free(asset, label, s, facing=focus)
                if got:
                    return got
        if label in ("office chair",):
            desks = [p for p in self.placed if p.label in ("desk", "corner desk")]
            for desk in desks:
                got = self._in_front(asset, label, s, desk, gap=0.02, face_anchor=True)
                if got:
                    return got
        if label in ("dining chair", "bar stool", "bench"):
            for table in [p for p in self.placed if p.label in ("dining table", "round table", "kitchen island")]:
                got = self._around_table(asset, label, s, table)
                if got:
                    return got
        if label in ABOVE:
            return self._wall_mounted(asset, label, s, self._find(ABOVE[label]))
        return self._by_kind(asset, label, s, kind)

    def _by_kind(self, asset, label, s, kind) -> Placed | None:
        if kind == "against-wall":
            return self._against_wall(asset, label, s)
        if kind == "wall-mounted":
            return self._wall_mounted(asset, label, s, None)
        if kind == "ceiling":
            return self._ceiling(asset, label, s)
        # free-standing floor objects: half of them along a wall, as people place them
        if self.rng.random() < 0.5:
            got = self._against_wall(asset, label, s)
            if got:
                return got
        return self._free(asset, label, s)

    def remove(self, names: set[str]) -> None:
        """Drop objects (e.g. invisible ones) and whatever stands on them."""
        gone = set(names)
        changed = True
        while changed:
            changed = False
            for p in self.placed:
                if p.name not in gone and p.support in gone:
                    gone.add(p.name)
                    changed = True
        self.placed = [p for p in self.placed if p.name not in gone]


def template_labels(room_type: str, count: int, rng: np.random.Generator) -> list[str]:
    """Labels for a random room of this type: the template's items by their probability,
    then more of its items at random until `count` (or the template runs out of tries)."""
    items = ROOM_TEMPLATES[room_type]
    labels = [label for label, p in items if rng.random() < p][:count]
    tries = 0
    while len(labels) < count and tries < 4 * count:
        labels.append(items[int(rng.integers(len(items)))][0])
        tries += 1
    return labels
