"""Loading `transformers` models from local folders (the `save_pretrained` layout), once
per process and device (the run's `device` setting, `pipeline.device`): a worker
process keeps every model it has loaded in `_cache`, warm between jobs.

Nothing is downloaded: every load is `local_files_only`, and a folder that is missing,
incomplete or not the expected model is a `Pano3DError` that names the folder and the
command that fetches it (`pipeline.registry.ModelWeights.fetch_command`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from models.cache import ModelCache, torch_device
from pipeline.errors import Pano3DError
from pipeline.registry import ModelWeights, weight_path

_cache = ModelCache()


def _check_layout(folder: Path, weights: ModelWeights) -> None:
    fetch = f"fetch it on a machine with internet: `{weights.fetch_command()}`"
    if not folder.is_dir():
        raise Pano3DError(f"no model folder {folder} ({weights.source}); {fetch}")
    if not (folder / "config.json").is_file():
        raise Pano3DError(f"{folder} has no config.json, so it is not a saved {weights.source}; {fetch}")
    if not any(folder.glob("*.safetensors")):
        raise Pano3DError(f"{folder} has no .safetensors weights, so it is not a saved {weights.source}; {fetch}")


def _model_type(folder: Path) -> str:
    try:
        return str(json.loads((folder / "config.json").read_text())["model_type"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise Pano3DError(f"{folder}/config.json is not a model config ({type(exc).__name__}: {exc})") from None


def load_model(weights: ModelWeights, class_name: str, on: Any) -> Any:
    """The `transformers` model `class_name` saved in `weights`' folder, in eval mode on
    the torch device `on` (a torch.device or its name: "cpu", "cuda:0"); cached per
    (folder, class, config time, device), so "cuda" and "cuda:0" are one entry."""
    import transformers

    folder = weight_path(weights)
    _check_layout(folder, weights)
    on = torch_device(on)
    key = (str(folder.resolve()), class_name, (folder / "config.json").stat().st_mtime, str(on))

    def read() -> Any:
        cls = getattr(transformers, class_name)
        replace = f"replace it: `{weights.fetch_command()}`"
        found = _model_type(folder)
        if found != cls.config_class.model_type:
            raise Pano3DError(
                f"{folder} holds a {found!r} model, not the {cls.config_class.model_type!r} model "
                f"{class_name} needs; {replace}"
            )
        try:
            model, info = cls.from_pretrained(folder, local_files_only=True, output_loading_info=True)
        except Exception as exc:  # a truncated file, an unreadable config: the user must replace the folder
            raise Pano3DError(
                f"{folder} does not load as {class_name} ({type(exc).__name__}: {exc}); {replace}"
            ) from None
        # transformers fills weights missing from the file with random ones: refuse that.
        bad = [*info.get("missing_keys", ()), *info.get("mismatched_keys", ())]
        if bad:
            raise Pano3DError(
                f"{folder} does not load as {class_name}: {len(bad)} weight(s) missing or of the wrong "
                f"shape (e.g. {sorted(map(str, bad))[0]}); {replace}"
            )
        return model.to(on).eval()

    return _cache.get_or_load(key, read)


def load_tokenizer(weights: ModelWeights) -> Any:
    """The tokenizer saved with the model in `weights`' folder (cached like the model)."""
    import transformers

    folder = weight_path(weights)
    _check_layout(folder, weights)
    key = (str(folder.resolve()), "tokenizer", (folder / "config.json").stat().st_mtime, "")

    def read() -> Any:
        try:
            return transformers.AutoTokenizer.from_pretrained(folder, local_files_only=True)
        except Exception as exc:
            raise Pano3DError(
                f"{folder} has no loadable tokenizer ({type(exc).__name__}: {exc}); "
                f"replace it: `{weights.fetch_command()}`"
            ) from None

    return _cache.get_or_load(key, read)
