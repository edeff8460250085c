"""Backends chosen by name, per stage.

Every stage of the pipeline has one or more backends. A backend registers itself
with a name, a one-line description, the device it runs on and what it needs (Python
modules, weight files), plus an optional probe for anything else. The pipeline picks
backends by the names in its config; ``pano3d info`` prints this table; the service
routes a job to the gpu queue when a backend it selects declares ``device="cuda"``.
Backend factories are imported lazily so nothing heavy loads unless selected.

Backends come from ``pipeline.backends`` (the built-in ones) and from every module
named by an entry point of the group ``pano3d.backends``, so a model package can
register its own by being installed.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:  # the stage API imports numpy and the config; the registry stays light
    from pipeline.stages.base import StageFunction

#: Stage order of the pipeline (paper section 3.1, plus the product's extra stages).
STAGES: tuple[str, ...] = (
    "segment",
    "depth",
    "crops",
    "generate",
    "align",
    "refine",
    "physics",
    "background",
    "compose",
    "export",
)
#: Entry-point group of modules that register backends when imported.
ENTRY_POINT_GROUP = "pano3d.backends"
#: Where relative weight paths of a backend are looked up.
MODELS_DIR_ENV = "PANO3D_MODELS_DIR"
Device = Literal["cpu", "cuda", "any"]


@dataclass(frozen=True)
class Availability:
    ok: bool
    reason: str = ""


def _always() -> Availability:
    return Availability(True)


def models_dir() -> Path:
    """The folder relative weight paths are resolved in: $PANO3D_MODELS_DIR, else ~/.cache/pano3d/models."""
    return Path(os.environ.get(MODELS_DIR_ENV) or Path.home() / ".cache" / "pano3d" / "models")


#: A ModelWeights path with one of these suffixes is a single checkpoint file, not a folder.
WEIGHT_FILE_SUFFIXES = (".pt", ".pth", ".ckpt", ".safetensors", ".bin")
#: The index file a saved model folder has, by library (any one will do).
FOLDER_INDEXES = ("config.json", "model_index.json", "pipeline.json")


@dataclass(frozen=True)
class ModelWeights:
    """A published model a backend loads, in the layout its library saves (one folder).

    path: the folder (or the single file), absolute or relative to `models_dir()`.
    source: where it is published: a Hugging Face repository id, or the URL of the file.
    licence: the weights' licence, as the model card states it.
    check: "module:function" `(folder, on="cpu")` that loads the folder on torch device
        `on` into its loader's per-process cache and raises when it cannot (``pano3d
        models`` runs it on the CPU; a worker warms its models with it); imported only
        when called.
    subfolder: the part of the repository used, when only one is; `path` then ends with it.
    files: for a folder whose library writes no index (LaMa's): the checkpoint files,
        relative to it, any one of which makes it complete; `source` publishes the first.
    """

    path: str
    source: str
    licence: str
    check: str = ""
    subfolder: str = ""
    files: tuple[str, ...] = ()

    def fetch_command(self) -> str:
        """The shell command that fetches it on a machine with internet, into the path expected
        here: `hf download` of a Hugging Face repository, `gdown` of a file shared on Google
        Drive (a plain download gets Drive's confirmation page), `curl` of a file published at a URL."""
        target = self.path if Path(self.path).is_absolute() else f"${MODELS_DIR_ENV}/{self.path}"
        if self.source.startswith("https://drive.google.com/"):
            return f"mkdir -p {Path(target).parent} && gdown --fuzzy '{self.source}' -O {target}"
        if self.source.startswith("https://"):
            into = f"{target}/{self.files[0]}" if self.files else target
            return f"curl -L --create-dirs -o {into} {self.source}"
        if self.subfolder:
            return f"hf download {self.source} --include '{self.subfolder}/*' --local-dir {Path(target).parent}"
        return f"hf download {self.source} --local-dir {target}"

    def present(self, folder: Path) -> Availability:
        """Whether `folder` holds what its library saves, by files only, no model loaded
        (`loads` loads it): a single checkpoint file is there and not empty; a folder with
        `files` holds one of them, not empty; any other folder has its library's index
        (config.json of `save_pretrained`, model_index.json of a diffusers pipeline,
        pipeline.json of TRELLIS) and .safetensors weights (below it, for a pipeline's
        component folders)."""
        if folder.suffix in WEIGHT_FILE_SUFFIXES:
            ok = folder.is_file() and folder.stat().st_size > 0
            return Availability(True) if ok else Availability(False, f"missing {folder}")
        if not folder.is_dir():
            return Availability(False, f"missing {folder}")
        if self.files:
            if any((folder / f).is_file() and (folder / f).stat().st_size > 0 for f in self.files):
                return Availability(True)
            return Availability(False, f"{folder} has none of {', '.join(self.files)}")
        if not any((folder / index).is_file() for index in FOLDER_INDEXES):
            return Availability(False, f"{folder} has no config.json")
        if not any(folder.rglob("*.safetensors")):
            return Availability(False, f"{folder} has no .safetensors weights")
        return Availability(True)

    def load(self, folder: Path, on: str = "cpu") -> None:
        """Load `folder` on device `on` with the model's own check (kept in its loader's
        cache); raises what the loader raises. No check: nothing to load."""
        if self.check:
            import_attr(self.check)(folder, on=on)

    def loads(self, folder: Path) -> Availability:
        """Whether `folder` loads on the CPU with the model's own check (no check: whether it exists)."""
        if not folder.exists():
            return Availability(False, f"missing {folder}")
        try:
            self.load(folder)
        except Exception as exc:  # the report names why, whatever the loader raised
            return Availability(False, f"{type(exc).__name__}: {exc}")
        return Availability(True)


@dataclass(frozen=True)
class Backend:
    """One backend of one stage.

    device: where it runs; "cuda" backends send their jobs to the gpu queue, "any" ones
    run wherever the job runs.
    modules: Python packages it imports (checked without importing them).
    weights: files or folders it loads, absolute or relative to `models_dir()`; a
        `ModelWeights` for a published model (``pano3d models`` lists its source and licence).
    probe: any further check; the declarations above are checked first.
    option_weights: (option, weights) pairs: weights loaded only when the stage's config
        sets that option ("inpaint=lama"); checked before a run that sets it, and listed by
        ``pano3d models``.
    optional_weights: weights it uses when they are there and runs without (a texture
        stage); listed by ``pano3d models``, never required.
    """

    stage: str
    name: str
    description: str
    factory: str  # "module:attribute", imported only when the backend is built
    probe: Callable[[], Availability] = field(default=_always)
    device: Device = "cpu"
    modules: tuple[str, ...] = ()
    weights: tuple[str | ModelWeights, ...] = ()
    option_weights: tuple[tuple[str, ModelWeights], ...] = ()
    optional_weights: tuple[ModelWeights, ...] = ()

    def available(self) -> Availability:
        try:
            for check in (requires_modules(*self.modules), self._device_check, self._weights_check, self.probe):
                found = check()
                if not found.ok:
                    return found
            return found
        except Exception as exc:  # a broken probe means "cannot run", never a crash
            return Availability(False, f"probe failed: {exc}")

    def _device_check(self) -> Availability:
        return requires_cuda() if self.device == "cuda" else Availability(True)

    def _weights_check(self) -> Availability:
        missing = [str(p) for p in self.weight_paths() if not p.exists()]
        if missing:
            return Availability(
                False, f"missing weights: {', '.join(missing)} (set {MODELS_DIR_ENV} or put them there)"
            )
        for w, path in zip(self.weights, self.weight_paths()):
            found = w.present(path) if isinstance(w, ModelWeights) else Availability(True)
            if not found.ok:
                return Availability(
                    False, f"incomplete weights: {found.reason} (`pano3d models` says how to fetch them)"
                )
        return Availability(True)

    @property
    def learned(self) -> bool:
        """Whether it loads a published model (a `ModelWeights` among its weights)."""
        return any(isinstance(w, ModelWeights) for w in self.weights)

    def weight_paths(self) -> list[Path]:
        return [weight_path(w) for w in self.weights]

    def options_available(self, section: object) -> Availability:
        """Whether the weights of the options that config `section` sets are there."""
        for option, w in self.option_weights:
            key, _, value = option.partition("=")
            if str(getattr(section, key, None)) == value:
                found = option_ready(w)
                if not found.ok:
                    return Availability(False, f"{option} needs its weights: {found.reason}")
        return Availability(True)

    def warm(self, on: str) -> list[str]:
        """Load every published model the backend declares on device `on`, once per
        process (the loaders cache them), so its jobs find them in memory; returns the
        folders loaded. Raises what a loader raises."""
        loaded = []
        for w, path in zip(self.weights, self.weight_paths()):
            if isinstance(w, ModelWeights) and w.check:
                w.load(path, on=on)
                loaded.append(str(path))
        return loaded

    def load(self) -> StageFunction:
        """The stage function (`pipeline.stages.base`), importing its module."""
        fn: StageFunction = import_attr(self.factory)
        return fn


def import_attr(spec: str) -> Any:
    """The attribute named by "module:attribute", importing the module."""
    module_name, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def option_ready(weights: ModelWeights) -> Availability:
    """Whether an option's weights are present (files only, as `ModelWeights.present`);
    the reason names the path, what is wrong with it and how to fetch it."""
    found = weights.present(weight_path(weights))
    if found.ok:
        return found
    return Availability(False, f"{found.reason} (set {MODELS_DIR_ENV} or fetch it: `{weights.fetch_command()}`)")


def weight_path(weights: str | ModelWeights) -> Path:
    """Where a backend's weights are expected: absolute, or under `models_dir()`."""
    p = Path(weights.path if isinstance(weights, ModelWeights) else weights)
    return p if p.is_absolute() else models_dir() / p


_REGISTRY: dict[tuple[str, str], Backend] = {}


def register(backend: Backend) -> Backend:
    if backend.stage not in STAGES:
        raise ValueError(f"unknown stage {backend.stage!r}; stages are {', '.join(STAGES)}")
    if backend.device not in ("cpu", "cuda", "any"):
        raise ValueError(f"backend {backend.name!r}: device must be cpu, cuda or any, not {backend.device!r}")
    _REGISTRY[(backend.stage, backend.name)] = backend
    return backend


def unregister(stage: str, name: str) -> None:
    """Remove a backend (a test's toy backend, a plugin being unloaded)."""
    _REGISTRY.pop((stage, name), None)


def backends(stage: str | None = None) -> list[Backend]:
    _load_builtin()
    items = [b for (s, _), b in _REGISTRY.items() if stage is None or s == stage]
    return sorted(items, key=lambda b: (STAGES.index(b.stage), b.name))


def get(stage: str, name: str) -> Backend:
    _load_builtin()
    try:
        return _REGISTRY[(stage, name)]
    except KeyError:
        known = ", ".join(b.name for b in backends(stage)) or "none"
        raise KeyError(f"no backend {name!r} for stage {stage!r}; available: {known}") from None


def warm(item: str, on: str) -> list[str]:
    """Load on device `on`, into the loaders' per-process caches, the published models of
    `item`: a backend ("segment.grounded-sam", `Backend.warm`) or a backend option
    ("background.layout=horizon"); returns the weights loaded. Raises KeyError for an
    unknown item and what a loader raises."""
    stage, _, name = item.partition(".")
    if "=" not in name:
        return get(stage, name).warm(on)
    for b in backends(stage):
        for option, w in b.option_weights:
            if option == name:
                path = weight_path(w)
                w.load(path, on=on)
                return [str(path)] if w.check else []
    known = ", ".join(f"{b.stage}.{o}" for b in backends() for o, _ in b.option_weights) or "none"
    raise KeyError(f"no option {name!r} of stage {stage!r} loads weights; options that do: {known}")


def learned_readiness() -> list[tuple[Backend, Availability]]:
    """Every backend that loads a published model, and whether it can run here: its
    packages importable (found, not imported), its device, and its weight folders
    holding what their library saves. Files only: no model is loaded, so a probe costs a
    few file lookups (``pano3d models`` loads each one to check it reads)."""
    return [(b, b.available()) for b in backends() if b.learned]


def option_readiness() -> list[tuple[str, Availability]]:
    """Every backend option that loads a published model ("background.inpaint=lama"), and
    whether its weights are there (files only, like `learned_readiness`)."""
    return [(f"{b.stage}.{option}", option_ready(w)) for b in backends() for option, w in b.option_weights]


def requires_modules(*modules: str) -> Callable[[], Availability]:
    """Probe that checks the given modules can be imported, without importing them."""

    def probe() -> Availability:
        missing = [m for m in modules if importlib.util.find_spec(m) is None]
        if missing:
            return Availability(False, "missing Python package(s): " + ", ".join(missing))
        return Availability(True)

    return probe


def requires_cuda() -> Availability:
    if importlib.util.find_spec("torch") is None:
        return Availability(False, "torch is not installed")
    import torch

    if not torch.cuda.is_available():
        return Availability(False, "no CUDA device")
    return Availability(True, torch.cuda.get_device_name(0))


_BUILTIN_MODULES = ("pipeline.backends",)
_loaded = False


def _load_builtin() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for name in _BUILTIN_MODULES:
        importlib.import_module(name)
    for entry in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        importlib.import_module(entry.value.partition(":")[0])
