"""Build an Alignment-VGGT, save it as safetensors with its model card, and load it back
strictly; start one from a published VGGT-1B checkpoint.

A checkpoint written by `save` is one `.safetensors` file whose metadata holds
`config` (the `AVGGTConfig` as JSON) and `card` (free-form JSON: data seeds, command,
validation figures). `load` rebuilds the model from that config and refuses any missing,
unexpected or mis-shaped key, naming them.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from models.avggt.config import AVGGTConfig
from models.avggt.model import AlignmentVGGT
from pipeline.errors import Pano3DError

#: Keys an A-VGGT has and VGGT-1B does not (they keep their initialisation when starting from VGGT-1B).
NEW_KEY_PREFIXES = (
    "aggregator.pose_embeddings.",
    "aggregator.camera_adapters.",
    "aggregator.depth_patch_embed.",
    "aggregator.depth_placeholder",
    "camera_head.empty_scale_tokens",
    "camera_head.embed_scale.",
    "camera_head.scale_branch.",
)
#: VGGT-1B heads this model does not have.
OTHER_HEAD_PREFIXES = ("point_head.", "depth_head.", "track_head.")


class CheckpointError(Pano3DError):
    """A weights file that does not fit the model (or cannot be read)."""


def build(cfg: AVGGTConfig, device: str | torch.device | None = None) -> AlignmentVGGT:
    """A randomly initialised model; `device="meta"` builds the layout without memory."""
    if device is None:
        return AlignmentVGGT(cfg)
    with torch.device(device):
        return AlignmentVGGT(cfg)


def _limited(keys: list[str], n: int = 6) -> str:
    shown = ", ".join(keys[:n])
    return shown + (f" and {len(keys) - n} more" if len(keys) > n else "")


def check_state(
    model: torch.nn.Module,
    state: Mapping[str, torch.Tensor],
    *,
    allow_missing: tuple[str, ...] = (),
    ignore_unexpected: tuple[str, ...] = (),
    source: str = "checkpoint",
) -> list[str]:
    """Raise CheckpointError unless `state` has exactly the model's keys and shapes.

    allow_missing / ignore_unexpected: key prefixes exempt from the check. Returns the
    allowed missing keys.
    """
    expected = model.state_dict()
    missing = sorted(k for k in expected if k not in state)
    unexpected = sorted(k for k in state if k not in expected and not k.startswith(ignore_unexpected))
    wrong = sorted(
        f"{k} {tuple(state[k].shape)} (model {tuple(v.shape)})"
        for k, v in expected.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    )
    tolerated = [k for k in missing if k.startswith(allow_missing)]
    missing = [k for k in missing if not k.startswith(allow_missing)]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing key(s): {_limited(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected key(s): {_limited(unexpected)}")
    if wrong:
        problems.append(f"{len(wrong)} key(s) of the wrong shape: {_limited(wrong, 3)}")
    if problems:
        raise CheckpointError(
            f"{source} does not fit the A-VGGT model ({'; '.join(problems)}); "
            "check that the file and the configuration belong together"
        )
    return tolerated


def read_state(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata) of a .safetensors file, or of a torch .pt/.pth state dict
    (optionally under a "model" key; no metadata)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no weights file at {path}; give the path of a .safetensors or .pt file")
    try:
        if path.suffix == ".safetensors":
            from safetensors import safe_open

            with safe_open(str(path), framework="pt") as f:
                return {k: f.get_tensor(k) for k in f.keys()}, dict(f.metadata() or {})
        state = torch.load(path, map_location="cpu", weights_only=True)
    except CheckpointError:
        raise
    except Exception as exc:
        raise CheckpointError(f"cannot read weights file {path}: {exc}") from exc
    if isinstance(state, Mapping) and "model" in state and isinstance(state["model"], Mapping):
        state = state["model"]
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path} is not a state dict of tensors")
    return dict(state), {}


def save(model: AlignmentVGGT, path: str | Path, card: Mapping[str, Any] | None = None) -> Path:
    """Write the weights (contiguous CPU copies) with the config and model card as metadata."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    metadata = {
        "config": json.dumps(model.cfg.to_dict()),
        "card": json.dumps(dict(card or {}), default=str),
        "format": "pano3d-avggt/1",
    }
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=metadata)
    tmp.replace(path)  # a crash mid-write never leaves a truncated checkpoint behind
    return path


def read_card(path: str | Path) -> tuple[AVGGTConfig, dict[str, Any]]:
    """(config, model card) stored in a checkpoint written by `save` (the weights stay on disk)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file() or path.suffix != ".safetensors":
        raise CheckpointError(f"no A-VGGT checkpoint at {path}; give a .safetensors file written by the trainer")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = dict(f.metadata() or {})
    except Exception as exc:
        raise CheckpointError(f"cannot read weights file {path}: {exc}") from exc
    return _config_from(meta, path), json.loads(meta.get("card", "{}"))


def _config_from(meta: Mapping[str, str], path: str | Path) -> AVGGTConfig:
    if "config" not in meta:
        raise CheckpointError(f"{path} carries no A-VGGT configuration; pass the configuration it was trained with")
    try:
        return AVGGTConfig.from_dict(json.loads(meta["config"]))
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path} has an unusable configuration: {exc}") from exc


def load(path: str | Path, cfg: AVGGTConfig | None = None, *, device: str | torch.device = "cpu") -> AlignmentVGGT:
    """The model of a checkpoint, every key checked (cfg: the file's own unless given)."""
    state, meta = read_state(path)
    cfg = cfg if cfg is not None else _config_from(meta, path)
    model = build(cfg)
    check_state(model, state, source=str(path))
    model.load_state_dict(state, strict=True)
    return model.to(device)


def init_from_vggt(model: AlignmentVGGT, path: str | Path) -> list[str]:
    """Fill `aggregator.*` and `camera_head.*` from a VGGT-1B checkpoint (`model.pt` or
    `.safetensors`) for fine-tuning; the other heads are dropped. Every VGGT key must fit;
    only the A-VGGT additions (conditioning, scale head) may be absent, and they keep
    their zero-safe initialisation. Returns those keys."""
    state, _ = read_state(path)
    state = {k: v for k, v in state.items() if not k.startswith(OTHER_HEAD_PREFIXES)}
    kept = check_state(model, state, allow_missing=NEW_KEY_PREFIXES, source=str(path))
    model.load_state_dict(state, strict=False)
    return kept
