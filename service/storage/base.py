"""The storage interface (`Storage`), its errors, and the keys and disk checks every
backend shares.

Keys look like `jobs/<job id>/inputs/panorama.png` or `jobs/<job id>/outputs/scene.glb`.
They are built only by `job_key`, from server-chosen input names and the pipeline's
output names (instance names there are restricted to [A-Za-z0-9_.-]), never from a
path in a request; `check_key` rejects anything that could leave the storage root.
"""

from __future__ import annotations

import errno
import hashlib
import re
import shutil
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

_SEGMENT = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$")
#: Bytes per chunk when streaming a file.
CHUNK = 256 * 1024


class StorageError(Exception):
    """A storage operation failed (missing key, unreachable backend)."""


class NotFound(StorageError):
    """The key does not exist."""


class InsufficientStorage(StorageError):
    """The disk would go below the configured free-space reserve (or is full)."""


def _existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def free_bytes(path: str | Path) -> int:
    """Free bytes (for this user) on the filesystem holding `path` (or its nearest existing parent)."""
    return shutil.disk_usage(_existing(Path(path))).free


def check_free_space(path: str | Path, need: int, reserve: int, what: str) -> None:
    """InsufficientStorage unless writing `need` bytes under `path` leaves `reserve` free.

    what: what would be written, for the message (e.g. "this upload").
    """
    free = free_bytes(path)
    if free - need < reserve:
        raise InsufficientStorage(
            f"the server's disk has {free / 2**20:.0f} MiB free, too little for {what} ({need / 2**20:.1f} MiB) "
            f"and its reserve of {reserve / 2**20:.0f} MiB (PANO3D_DISK_RESERVE_BYTES); try again once space "
            "has been freed"
        )


def is_disk_full(exc: BaseException | None) -> bool:
    """True for a write that failed because the disk (or the user's quota) is full."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, InsufficientStorage) or (
            isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)
        ):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def check_key(key: str) -> str:
    """`key` if every `/`-separated segment is a plain name (letters, digits, `_ . -`,
    not starting with a dot); ValueError otherwise."""
    parts = key.split("/")
    if not key or any(not _SEGMENT.match(p) or p in (".", "..") for p in parts):
        raise ValueError(f"unsafe storage key {key!r}")
    return key


def job_prefix(job_id: str) -> str:
    """The prefix of every stored file of a job."""
    return check_key(f"jobs/{job_id}") + "/"


def job_key(job_id: str, area: str, name: str) -> str:
    """The key of file `name` (may contain `/`) in a job's `inputs` or `outputs` area."""
    if area not in ("inputs", "outputs"):
        raise ValueError(f"unknown job storage area {area!r}")
    return check_key(f"jobs/{job_id}/{area}/{name}")


@dataclass(frozen=True)
class ObjectInfo:
    key: str
    size: int
    etag: str  # quoted, as sent in the ETag header
    modified: float  # POSIX seconds


class Storage(ABC):
    """Put, get, stream byte ranges, list, delete, and a direct URL where one exists."""

    @abstractmethod
    def put(self, key: str, data: bytes | IO[bytes]) -> ObjectInfo:
        """Store bytes or the rest of a binary file object under `key` (replacing it)."""

    def put_new(self, key: str, data: bytes | IO[bytes]) -> ObjectInfo:
        """`put` for a key that holds nothing yet and that nothing reads until the caller
        says so (a job's inputs, stored before its record exists): a backend may skip what
        keeps `put` atomic to readers. Every backend's `put` is fine here."""
        return self.put(key, data)

    def put_file(self, key: str, path: str | Path) -> ObjectInfo:
        with open(path, "rb") as f:
            return self.put(key, f)

    @abstractmethod
    def stat(self, key: str) -> ObjectInfo:
        """Size and ETag of `key`; NotFound when it does not exist."""

    @abstractmethod
    def stream(self, key: str, start: int = 0, end: int | None = None) -> Iterator[bytes]:
        """Bytes start..end (inclusive; end None = the last byte) in chunks."""

    def get(self, key: str) -> bytes:
        return b"".join(self.stream(key))

    def download(self, key: str, path: str | Path) -> Path:
        """Copy `key` into a local file (the worker's work area)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as f:
            for chunk in self.stream(key):
                f.write(chunk)
        return path

    @abstractmethod
    def list(self, prefix: str) -> list[ObjectInfo]:
        """Every object whose key starts with `prefix`, sorted by key."""

    @abstractmethod
    def delete(self, key: str) -> None:
        """Remove `key` (no error when it is already gone)."""

    def delete_prefix(self, prefix: str) -> int:
        items = self.list(prefix)
        for item in items:
            self.delete(item.key)
        return len(items)

    @abstractmethod
    def url(self, key: str, filename: str, content_type: str) -> str | None:
        """A short-lived URL a client can download `key` from directly, served as
        `filename` with `content_type` (S3: presigned), or None when the API must
        stream it (local files)."""

    @abstractmethod
    def check(self) -> None:
        """Raise StorageError unless the backend is reachable and writable (readiness)."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()
