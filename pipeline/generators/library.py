"""The `library` generator: catalogue assets ranked by appearance against the crop.

Candidates are the assets whose label or synonym matches the instance label; with no
label, or no match, every asset except room structure (walls, floors, doors, stairs:
category "structure", which prompts never match either). They are ranked by their
cached templates (`retrieval`), the best SHORTLIST are verified from the crop's own
viewpoint (`verify`), and the best `candidates` are returned with their yaw hint. With
a room belief (`context`: what the scene's other objects point to) the verified ones
are ordered by score times context factor.

A scene is two passes: `matches` for every object, then `assets` with each object's
belief from the others' votes (`vote`, `context.leave_one_out`); `generate` is both
for one object.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Collection
from pathlib import Path

from pipeline.assets import AssetLibrary
from pipeline.errors import Pano3DError
from pipeline.generators import verify as verification
from pipeline.generators.base import HINT_ASSET_ID, HINT_SIZE, HINT_YAW
from pipeline.generators.cache import library_templates
from pipeline.generators.context import RoomBelief, rerank, room_votes
from pipeline.generators.query import crop_query
from pipeline.generators.retrieval import Match, TemplateIndex, asset_terms, coarse_rank
from pipeline.generators.templates import AssetTemplates, TemplateSettings
from pipeline.render.raycast import RayCaster
from pipeline.scene import Asset, CropView

SHORTLIST = 8
#: Stacked pool indexes kept in memory (one per label seen, plus the whole library).
INDEXES = 16
STRUCTURE = "structure"


class LibraryGenerator:
    """Retrieval from an AssetLibrary. Templates are loaded from the cache (or rendered
    and cached) the first time an asset is in a pool, so a labelled scene only ever
    touches the assets its labels name."""

    name = "library"

    def __init__(
        self,
        library: AssetLibrary,
        settings: TemplateSettings | None = None,
        cache_dir: str | Path | None = None,
        candidates: int = 3,
        shortlist: int = SHORTLIST,
        casters: int = 32,
    ) -> None:
        self.library = library
        self.settings = settings or TemplateSettings()
        self.cache_dir = cache_dir
        self.candidates = candidates
        self.shortlist = shortlist
        self._templates: dict[str, AssetTemplates] = {}
        self._indexes: OrderedDict[tuple[str, ...], TemplateIndex] = OrderedDict()
        self._casters: OrderedDict[str, RayCaster] = OrderedDict()
        self._max_casters = casters
        self._lock = threading.Lock()

    def prepare(self, ids: list[str] | None = None) -> LibraryGenerator:
        """Load or render the templates of `ids` (default: every asset) now, not on first use."""
        missing = [i for i in (self.library.ids() if ids is None else ids) if i not in self._templates]
        if missing:
            loaded = library_templates(self.library, self.settings, missing, self.cache_dir)
            with self._lock:
                self._templates.update(loaded)
        return self

    def index(self, ids: list[str]) -> TemplateIndex:
        """The stacked templates of a pool (the last few pools are kept)."""
        key = tuple(ids)
        with self._lock:
            if key in self._indexes:
                self._indexes.move_to_end(key)
                return self._indexes[key]
        self.prepare(ids)
        index = TemplateIndex.build(self.library, {i: self._templates[i] for i in ids}, self.settings)
        with self._lock:
            self._indexes[key] = index
            while len(self._indexes) > INDEXES:
                self._indexes.popitem(last=False)
        return index

    def kind(self, label: str | None, exclude: Collection[str] = ()) -> list[str]:
        """The assets of the label's kind (by name or synonym), less `exclude` (a
        benchmark's left-out asset); [] without a label."""
        return [i for i in self.library.find(label) if i not in exclude] if label else []

    def pool(self, label: str | None, exclude: Collection[str] = ()) -> list[str]:
        """The asset ids ranked for an instance label (see the module docstring), less
        `exclude`."""
        return self.kind(label, exclude) or [
            i for i in self.library.ids() if self.library.entry(i).category != STRUCTURE and i not in exclude
        ]

    def rank(self, view: CropView, ids: list[str]) -> list[Match]:
        """Appearance ranking of `ids` against the crop, best first (verified shortlist, then the rest)."""
        query = crop_query(view, self.settings)
        coarse = coarse_rank(self.index(ids), query.appearance, query.cues)
        verified = [
            verification.verify(self._caster(m.asset_id), m, asset_terms(self.library, m.asset_id), query, view.lat_deg)
            for m in coarse[: self.shortlist]
        ]
        verified.sort(key=lambda m: -m.score)
        return verified + coarse[self.shortlist :]

    def matches(self, view: CropView, label: str | None, exclude: Collection[str] = ()) -> list[Match]:
        """The ranking of the instance's pool (`pool`), best first (no context)."""
        ids = self.pool(label, exclude)
        if not ids:
            raise Pano3DError(
                f"the library {self.library.folder} has no assets to choose from; "
                "add assets to its catalogue.json (docs/assets.md)"
            )
        return self.rank(view, ids)

    def rooms_of(self, asset_id: str) -> tuple[str, ...]:
        return self.library.entry(asset_id).rooms

    def vote(self, matches: list[Match]) -> dict[str, float]:
        """The room-type vote of an object ranked `matches` (`context.room_votes` of its best)."""
        if not matches or not self.rooms_of(matches[0].asset_id):
            return {}
        return room_votes(self.rooms_of(matches[0].asset_id), matches[0].score)

    def assets(self, matches: list[Match], belief: RoomBelief | None = None) -> list[Asset]:
        """The best `candidates` of a ranking, ordered with the room belief when given."""
        return [self._asset(m) for m in rerank(matches, self.rooms_of, belief, self.shortlist)[: self.candidates]]

    def generate(self, view: CropView, label: str | None, seed: int) -> list[Asset]:
        """The best `candidates` assets of one object, without room context (deterministic:
        seed is unused)."""
        return self.assets(self.matches(view, label))

    def _asset(self, m: Match) -> Asset:
        entry = self.library.entry(m.asset_id)
        return Asset(
            source=f"library:{m.asset_id}",
            mesh=self.library.load(m.asset_id),
            score=m.score,
            hints={HINT_ASSET_ID: m.asset_id, HINT_YAW: m.yaw_deg, HINT_SIZE: tuple(entry.size)},
        )

    def _caster(self, asset_id: str) -> RayCaster:
        with self._lock:
            caster = self._casters.get(asset_id)
            if caster is not None:
                self._casters.move_to_end(asset_id)
                return caster
        caster = RayCaster(self.library.load(asset_id))
        with self._lock:
            self._casters[asset_id] = caster
            while len(self._casters) > self._max_casters:
                self._casters.popitem(last=False)
        return caster
