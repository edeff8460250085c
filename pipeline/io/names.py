"""Instance names and labels. Names become file names (objects/<name>.glb), so they are
restricted to [A-Za-z0-9_.-]; labels are free text ("bathroom cabinet")."""

from __future__ import annotations

import re

_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")
_NUMBER_SUFFIX = re.compile(r"_\d+$")
#: Longest name kept: room for suffixes and extensions under common 255-byte limits.
MAX_NAME_LENGTH = 100


def safe_name(name: str) -> str:
    """`name` with every run of other characters replaced by "_", no leading dots or
    separators (so never "", "." or ".."), at most MAX_NAME_LENGTH characters; "object"
    when nothing is left."""
    out = _UNSAFE.sub("_", name.strip()).lstrip("._-")[:MAX_NAME_LENGTH]
    return out or "object"


def label_from_name(name: str) -> str:
    """Conventions section 7: the label is the name without a trailing _<n>; underscores
    read as spaces ("bathroom_cabinet_0" -> "bathroom cabinet")."""
    label = " ".join(_NUMBER_SUFFIX.sub("", name).replace("_", " ").split())
    return label or "object"


def numbered_names(labels: list[str]) -> list[str]:
    """Names for unnamed instances: <label>_<k>, k counting from 0 per label in order
    (the synthetic generator's scheme), e.g. ["chair", "chair"] -> chair_0, chair_1."""
    seen: dict[str, int] = {}
    names = []
    for label in labels:
        base = safe_name(label.replace(" ", "_"))
        k = seen.get(base, 0)
        seen[base] = k + 1
        names.append(f"{base}_{k}")
    return names
