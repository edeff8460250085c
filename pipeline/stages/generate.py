"""Generate stage (paper section 3.2.1): one or more candidate assets per instance, in
the asset local frame, through the generator interface of `pipeline.generators`.

Backends:
- `library`: catalogue assets ranked by appearance against the crop (label matches
  first), with a depth-lift put first when the best score is below
  `generate.lift_below` and the crop has depth;
- `depth-lift`: the crop's depth lifted to a closed mesh;
- `upload`: the user's mesh for the instance (`SceneInputs.assets`, by instance
  name); instances without one use `library`;
- `library-label`: the first library assets whose label matches, without ranking.

Each object's candidates (best first) go to `state.candidates`; `obj.asset` is the first.
"""

from __future__ import annotations

from functools import lru_cache

from pipeline.assets import AssetLibrary
from pipeline.errors import Pano3DError
from pipeline.generators import DepthLiftGenerator, LibraryGenerator, UploadGenerator
from pipeline.generators.base import Generator
from pipeline.scene import Asset, CropView


@lru_cache(maxsize=4)
def library_for(folder: str | None) -> AssetLibrary:
    return AssetLibrary.default() if folder is None else AssetLibrary.from_folder(folder)


@lru_cache(maxsize=4)
def library_generator(folder: str | None, cache_dir: str | None, candidates: int) -> LibraryGenerator:
    """One generator per library and cache, so templates load once per process (an
    asset's first use renders its templates if the cache has none: ~0.3 s each)."""
    return LibraryGenerator(library_for(folder), cache_dir=cache_dir, candidates=candidates)


def _run(state, ctx, pick) -> dict:
    """Run pick(obj, view) -> list[Asset] for every object; store candidates and obj.asset."""
    from pipeline.runner import run_per_object

    candidates: dict[str, list[Asset]] = {}

    def one(obj):
        view = state.crops.get(obj.name)
        if view is None:
            raise Pano3DError("no crop of this instance (the crops stage failed for it)")
        found = pick(obj, view)
        if not found:
            raise Pano3DError("the generator returned no candidate")
        candidates[obj.name] = found
        obj.asset = found[0]

    run_per_object(ctx, state, one)
    return {"objects": state.objects, "candidates": candidates}


def _with_lift(generator: Generator, lift: DepthLiftGenerator, below: float, seed: int):
    def pick(obj, view: CropView) -> list[Asset]:
        found = generator.generate(view, obj.label, seed)
        if view.depth is not None and found[0].score < below:
            try:
                return lift.generate(view, obj.label, seed) + found
            except Pano3DError:
                return found  # the depth is too poor to lift: the library's best guess stands
        return found
    return pick


def _library_pick(ctx):
    cfg = ctx.config.generate
    gen = library_generator(cfg.library, cfg.cache_dir, cfg.candidates)
    return _with_lift(gen, DepthLiftGenerator(gen.library, cfg.lift_thickness), cfg.lift_below, ctx.config.seed)


def library(state, ctx) -> dict:
    return _run(state, ctx, _library_pick(ctx))


def depth_lift(state, ctx) -> dict:
    cfg = ctx.config.generate
    lift = DepthLiftGenerator(library_for(cfg.library), cfg.lift_thickness)
    return _run(state, ctx, lambda obj, view: lift.generate(view, obj.label, ctx.config.seed))


def upload(state, ctx) -> dict:
    cfg = ctx.config.generate
    files = state.inputs.assets
    fallback = None

    def pick(obj, view: CropView) -> list[Asset]:
        nonlocal fallback
        if obj.name in files:
            return UploadGenerator(files[obj.name], cfg.upload_up, cfg.upload_front).generate(view, obj.label,
                                                                                              ctx.config.seed)
        fallback = fallback or _library_pick(ctx)
        return fallback(obj, view)

    return _run(state, ctx, pick)


def library_label(state, ctx) -> dict:
    cfg = ctx.config.generate
    lib = library_for(cfg.library)

    def pick(obj, view: CropView) -> list[Asset]:
        ids = lib.find(obj.label)
        if not ids:
            raise Pano3DError(f"no library asset has the label or synonym {obj.label!r}; rename the instance "
                              f"(e.g. chair_1.png), add an asset with that label to the library, or choose "
                              f"another generator (--set generate.backend=library ranks the whole library)")
        return [Asset(source=f"library:{i}", mesh=lib.load(i), score=1.0,
                      hints={"size": tuple(lib.entry(i).size), "asset_id": i}) for i in ids[:cfg.candidates]]

    return _run(state, ctx, pick)
