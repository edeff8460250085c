"""Generate stage, minimal backend `library-label`: the library asset whose label (or
synonym) matches the instance label. The appearance-ranked `library` generator,
`depth-lift` and `upload` arrive with the generator issue behind the same interface."""

from __future__ import annotations

from functools import lru_cache

from pipeline.assets import AssetLibrary
from pipeline.errors import Pano3DError
from pipeline.scene import Asset


@lru_cache(maxsize=4)
def library_for(folder: str | None) -> AssetLibrary:
    return AssetLibrary.default() if folder is None else AssetLibrary.from_folder(folder)


def library_label(state, ctx) -> dict:
    from pipeline.runner import run_per_object

    lib = library_for(ctx.config.generate.library)
    k = ctx.config.generate.top_k
    candidates: dict[str, list[Asset]] = {}

    def one(obj):
        ids = [i for i in lib.find(obj.label)]
        if not ids:
            raise Pano3DError(f"no library asset has the label or synonym {obj.label!r}; rename the instance "
                              f"(e.g. chair_1.png), add an asset with that label to the library, or choose "
                              f"another generator")
        chosen = ids[:k]
        candidates[obj.name] = [Asset(source=f"library:{i}", mesh=lib.load(i), score=1.0,
                                      hints={"size": list(lib.entry(i).size), "asset_id": i}) for i in chosen]
        obj.asset = candidates[obj.name][0]

    run_per_object(ctx, state, one)
    return {"objects": state.objects}
