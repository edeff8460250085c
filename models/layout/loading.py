"""Loading a HorizonNet checkpoint in the release's format, once per process and device.

The release (`misc/utils.py` of sunset1995/HorizonNet) saves one `torch.save` file: a
dict with `kwargs` (the constructor's arguments: `backbone`, `use_rnn`) and `state_dict`
(and `args`, the training options, not needed here). It is read with torch's safe
unpickler (`weights_only=True`: tensors and plain containers only, no code runs) and
loaded with strict key matching: a file with missing, extra or mis-shaped weights is a
`Pano3DError` that names the file and the command that fetches a good one, never a
half-random model.

Loaded models are kept per (file, modification time, device) in `_cache`, so a worker
loads each once and keeps it warm between jobs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from models.cache import ModelCache, torch_device
from models.layout.horizonnet import HorizonNet
from pipeline.backends import HORIZONNET
from pipeline.errors import Pano3DError
from pipeline.registry import ModelWeights, weight_path

_cache = ModelCache()
#: Constructor arguments a checkpoint's `kwargs` may carry (`HorizonNet`).
KWARGS = ("backbone", "use_rnn", "width", "blocks", "rnn_hidden")


def _read(path: Path, fetch: str) -> tuple[dict[str, Any], dict[str, Any]]:
    import torch

    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, not a torch file, or pickled objects beyond tensors
        raise Pano3DError(
            f"{path} does not read as a HorizonNet checkpoint ({type(exc).__name__}: {exc}); {fetch}"
        ) from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("kwargs"), dict) or "state_dict" not in ckpt:
        found = sorted(map(str, ckpt)) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise Pano3DError(
            f"{path} is not a HorizonNet checkpoint (a dict with 'kwargs' and 'state_dict'; found {found}); {fetch}"
        )
    unknown = sorted(set(ckpt["kwargs"]) - set(KWARGS))
    if unknown:
        raise Pano3DError(f"{path} asks for a HorizonNet with unknown arguments {unknown}; {fetch}")
    return dict(ckpt["kwargs"]), dict(ckpt["state_dict"])


def load(weights: ModelWeights = HORIZONNET, on: Any = "cpu") -> HorizonNet:
    """The HorizonNet in `weights`' file, in eval mode on torch device `on` (a
    torch.device or its name); cached per (file, modification time, device)."""

    path = weight_path(weights)
    fetch = f"fetch it on a machine with internet: `{weights.fetch_command()}`"
    if not path.is_file():
        raise Pano3DError(f"no HorizonNet checkpoint {path} ({weights.source}); {fetch}")
    on = torch_device(on)
    key = (str(path.resolve()), path.stat().st_mtime, str(on))

    def read() -> HorizonNet:
        kwargs, state = _read(path, fetch)
        try:
            net = HorizonNet(**kwargs)
        except (TypeError, ValueError) as exc:
            raise Pano3DError(f"{path}: {exc}; {fetch}") from None
        # Forks of the release register the normalisation constants as buffers; they are fixed here.
        for name in ("x_mean", "x_std"):
            state.pop(name, None)
        try:
            net.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise Pano3DError(
                f"{path} does not match the HorizonNet it describes ({str(exc).splitlines()[0]} ...); {fetch}"
            ) from None
        return net.to(on).eval()

    return _cache.get_or_load(key, read)


def check(path: Path, on: str = "cpu") -> None:
    """``pano3d models``' check and a worker's warm-up (`pipeline.registry.ModelWeights.check`):
    the file loads on device `on` into the cache."""
    load(ModelWeights(str(Path(path).resolve()), HORIZONNET.source, HORIZONNET.licence), on=on)
