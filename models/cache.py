"""Loaded models kept per process: a worker loads each selected model once, after the
fork, and its later jobs reuse it (docs/models.md, "warm").

Every loader keys its entry by what identifies the loaded bytes on their device: the
weights file (or folder), its modification time (a replaced checkpoint loads again) and
the resolved torch device (`torch_device`), so "cuda" and "cuda:0" are one entry.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Hashable
from typing import Any, TypeVar

T = TypeVar("T")


def torch_device(on: Any) -> Any:
    """torch.device of `on` (a torch.device or its name), "cuda" made "cuda:<current>"."""
    import torch

    on = torch.device(on)
    if on.type == "cuda" and on.index is None:
        on = torch.device("cuda", torch.cuda.current_device())
    return on


class ModelCache(dict[Hashable, Any]):
    """A dict of loaded models (readable as one, e.g. by the tests) whose entries are made
    under a lock, so two threads asking for one model load it once."""

    def __init__(self, keep: int | None = None) -> None:
        """keep: most entries held at once (the oldest go first); None: all."""
        super().__init__()
        self.keep = keep
        self._lock = threading.Lock()

    def get_or_load(self, key: Hashable, load: Callable[[], T]) -> T:
        """The entry `key`, made by `load()` when absent (an exception leaves no entry)."""
        with self._lock:
            if key not in self:
                if self.keep is not None:
                    while len(self) >= self.keep:
                        del self[next(iter(self))]
                self[key] = load()
            return self[key]
