"""Generate stage (paper section 3.2.1): one or more candidate assets per instance, in
the asset local frame, through the generator interface of `pipeline.generators`.

Backends:
- `library`: catalogue assets ranked by appearance against the crop, in two passes:
  every object is ranked, then each object's verified candidates are ordered with the
  room type the other objects point to (`pipeline.generators.context`;
  `generate.context`, `generate.room`). A label whose kind the library has is ranked
  within that kind; a label whose kind the library lacks never gets an asset of
  another kind: when the size table knows it, its shape is a proxy, the depth-lift of
  the crop's depth when there is depth, else a box at its typical size coloured from
  the crop (`pipeline.generators.proxy`); only a label nothing knows is ranked against
  the whole library. A depth-lift is put first when the best score is below
  `generate.lift_below` and there is depth;
- `depth-lift`: the crop's depth lifted to a closed mesh;
- `upload`: the user's mesh for the instance (`SceneInputs.assets`, by instance
  name); instances without one use `library`;
- `library-label`: the first library assets whose label matches, without ranking;
- `trellis`, `amodal3r`, `hunyuan3d` (GPU, `models/generation/image_to_3d.py`): the model's asset
  from the crop first, the library's ranked candidates behind it (`run_library`'s
  `first`), the library alone for an object the model fails on.

Each object's candidates (best first) go to `state.candidates`; `obj.asset` is the first.
Only the objects `SceneInputs.generate_only` names get them when it is set (a multi-view
run's other views give theirs); the room belief of `context` then comes from those.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from functools import lru_cache

import numpy as np

from pipeline.assets import library_for
from pipeline.errors import Pano3DError
from pipeline.generators import DepthLiftGenerator, LibraryGenerator, UploadGenerator
from pipeline.generators.context import RoomBelief, known_room, leave_one_out
from pipeline.generators.proxy import box_proxy
from pipeline.generators.retrieval import Match
from pipeline.priors.sizes import typical_size
from pipeline.scene import Asset, CropView, ObjectResult
from pipeline.stages.base import PipelineState, StageContext, StageOutput, run_per_object

#: What a generate backend does for one object: its candidates, best first.
Pick = Callable[[ObjectResult, CropView], list[Asset]]


@lru_cache(maxsize=4)
def library_generator(folder: str | None, cache_dir: str | None, candidates: int) -> LibraryGenerator:
    """One generator per library and cache, so templates load once per process (an
    asset's first use renders its templates if the cache has none: ~0.3 s each)."""
    return LibraryGenerator(library_for(folder), cache_dir=cache_dir, candidates=candidates)


def _view(state: PipelineState, obj: ObjectResult) -> CropView:
    view = state.crops.get(obj.name)
    if view is None:
        raise Pano3DError("no crop of this instance (the crops stage failed for it)")
    return view


def generates(state: PipelineState, obj: ObjectResult) -> bool:
    """Whether this run makes the object's asset (`SceneInputs.generate_only`: a
    multi-view run gives the others the asset another view generated)."""
    only = state.inputs.generate_only
    return only is None or obj.name in only


def _run(state: PipelineState, ctx: StageContext, pick: Pick, span: tuple[float, float] = (0.0, 1.0)) -> StageOutput:
    """Run pick(obj, view) -> list[Asset] for every object; store candidates and obj.asset."""
    candidates: dict[str, list[Asset]] = {}

    def one(obj: ObjectResult) -> None:
        if not generates(state, obj):
            return
        found = pick(obj, _view(state, obj))
        if not found:
            raise Pano3DError("the generator returned no candidate")
        candidates[obj.name] = found
        obj.asset = found[0]

    run_per_object(ctx, state, one, span)
    return {"objects": state.objects, "candidates": candidates}


def _lift_first(
    found: list[Asset], view: CropView, label: str | None, lift: DepthLiftGenerator, below: float, seed: int
) -> list[Asset]:
    """found, with a depth-lift put first when its best score is under `below` and there is depth."""
    if view.depth is not None and found[0].score < below:
        try:
            return lift.generate(view, label, seed) + found
        except Pano3DError:
            return found  # the depth is too poor to lift: the library's best guess stands
    return found


def _proxy(view: CropView, label: str, size: np.ndarray, lift: DepthLiftGenerator, seed: int) -> list[Asset]:
    """A proxy for a label whose kind the library lacks: the depth-lift of the crop's
    depth (its body the label's typical depth) when there is depth, and the box at the
    label's typical size (`pipeline.generators.proxy`)."""
    box = [box_proxy(view, size)]
    if view.depth is None:
        return box
    try:
        return lift.generate(view, label, seed) + box
    except Pano3DError:
        return box  # the depth is too poor to lift


def room_beliefs(
    gen: LibraryGenerator, matches: dict[str, list[Match]], known: RoomBelief | None = None
) -> dict[str, RoomBelief]:
    """Each ranked object's room belief: `known` when given, else from the other objects' votes."""
    if known is not None:
        return {name: known for name in matches}
    return leave_one_out({name: gen.vote(m) for name, m in matches.items()}, gen.library.room_types())


#: The share of the stage's progress of the ranking pass: nearly all of its time.
RANK_SHARE = 0.9


def run_library(
    state: PipelineState,
    ctx: StageContext,
    exclude_of: Callable[[str], tuple[str, ...]] = lambda name: (),
    own: Mapping[str, Pick] | None = None,
    first: Callable[[ObjectResult, CropView, Callable[[], list[Asset]]], list[Asset]] | None = None,
) -> StageOutput:
    """The library backend's two passes: rank every object (its pool less
    exclude_of(name)), then order each with its room belief, load its candidates and
    put a depth-lift first where the best score is low. Objects in `own` get their
    candidates from own[name](obj, view) instead (uploads). With `first`, each object's
    candidates are first(obj, view, library) where library() gives the library's (a
    learned generator putting its asset before them, or falling back to them)."""
    cfg = ctx.config.generate
    gen = library_generator(cfg.library, cfg.cache_dir, cfg.candidates)
    own = own or {}
    # a room type the library does not name fails here, before the ranking
    known = known_room(gen.library.room_types(), cfg.room) if cfg.context and cfg.room else None
    ranked: dict[str, list[Match]] = {}

    def proxied(obj: ObjectResult) -> np.ndarray | None:
        """The typical size of a label the size table knows and the library's catalogue
        has no asset of. (A benchmark's left-out asset does not count: in `library-loo`
        with exact depth an asset of another kind, aligned at the label's size, overlapped
        the true box better than the proxy's depth-lift, by 0.08 IoU-B on 5 rooms.)"""
        return None if not obj.label or gen.library.find(obj.label) else typical_size(obj.label)

    def rank(obj: ObjectResult) -> None:
        if generates(state, obj) and obj.name not in own and proxied(obj) is None:
            ranked[obj.name] = gen.matches(_view(state, obj), obj.label, exclude_of(obj.name))

    run_per_object(ctx, state, rank, (0.0, RANK_SHARE))
    beliefs = room_beliefs(gen, ranked, known) if cfg.context else {}
    lift = DepthLiftGenerator(gen.library, cfg.lift_thickness)

    def pick(obj: ObjectResult, view: CropView) -> list[Asset]:
        if obj.name in own:
            return own[obj.name](obj, view)
        size = proxied(obj)
        if size is not None:
            return _proxy(view, obj.label, size, lift, ctx.config.seed)

        def library() -> list[Asset]:
            found = gen.assets(ranked[obj.name], beliefs.get(obj.name))
            return _lift_first(found, view, obj.label, lift, cfg.lift_below, ctx.config.seed)

        return first(obj, view, library) if first is not None else library()

    return _run(state, ctx, pick, (RANK_SHARE, 1.0))


def library(state: PipelineState, ctx: StageContext) -> StageOutput:
    return run_library(state, ctx)


def depth_lift(state: PipelineState, ctx: StageContext) -> StageOutput:
    cfg = ctx.config.generate
    lift = DepthLiftGenerator(ctx.library, cfg.lift_thickness)
    return _run(state, ctx, lambda obj, view: lift.generate(view, obj.label, ctx.config.seed))


def upload(state: PipelineState, ctx: StageContext) -> StageOutput:
    cfg = ctx.config.generate

    def uploaded(path: str) -> Pick:
        return lambda obj, view: UploadGenerator(path, cfg.upload_up, cfg.upload_front).generate(
            view, obj.label, ctx.config.seed
        )

    return run_library(state, ctx, own={name: uploaded(path) for name, path in state.inputs.assets.items()})


def library_label(state: PipelineState, ctx: StageContext) -> StageOutput:
    cfg = ctx.config.generate
    lib = ctx.library

    def pick(obj: ObjectResult, view: CropView) -> list[Asset]:
        ids = lib.find(obj.label)
        if not ids:
            raise Pano3DError(
                f"no library asset has the label or synonym {obj.label!r}; rename the instance "
                f"(e.g. chair_1.png), add an asset with that label to the library, or choose "
                f"another generator (generate.backend=library ranks the whole library)"
            )
        return [
            Asset(
                source=f"library:{i}",
                mesh=lib.load(i),
                score=1.0,
                hints={"size": tuple(lib.entry(i).size), "asset_id": i},
            )
            for i in ids[: cfg.candidates]
        ]

    return _run(state, ctx, pick)
