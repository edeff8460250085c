"""The local-filesystem storage backend: files under a root folder."""

from __future__ import annotations

import os
import shutil
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, BinaryIO

from service.storage.base import (
    CHUNK,
    InsufficientStorage,
    NotFound,
    ObjectInfo,
    Storage,
    StorageError,
    check_key,
    is_disk_full,
)


class LocalStorage(Storage):
    """Files under a root folder; writes are atomic (temp file + rename)."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def put(self, key: str, data: bytes | IO[bytes]) -> ObjectInfo:
        # os-level calls on str paths, and the folder made only when the temp file cannot
        # be: a job's seven inputs paid 0.2 ms each in pathlib, mkdir and a second stat.
        path = str(self._path(key))
        folder = os.path.dirname(path)
        try:
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=".put-")
        except FileNotFoundError:
            os.makedirs(folder, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=".put-")
        try:
            written = _write(os.fdopen(fd, "wb"), data)
            os.replace(tmp, path)  # the rename keeps size and mtime
        except BaseException as exc:
            Path(tmp).unlink(missing_ok=True)
            if is_disk_full(exc):
                raise _disk_full(key) from None
            raise
        return _info(key, written)

    def put_new(self, key: str, data: bytes | IO[bytes]) -> ObjectInfo:
        # Written in place: no temp file and rename (half of put's cost for small files).
        path = str(self._path(key))
        try:
            f = open(path, "xb")
        except FileNotFoundError:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            f = open(path, "xb")
        try:
            written = _write(f, data)
        except BaseException as exc:
            Path(path).unlink(missing_ok=True)
            if is_disk_full(exc):
                raise _disk_full(key) from None
            raise
        return _info(key, written)

    def stat(self, key: str) -> ObjectInfo:
        try:
            st = self._path(key).stat()
        except FileNotFoundError:
            raise NotFound(key) from None
        if not stat.S_ISREG(st.st_mode):
            raise NotFound(key)
        return _info(key, st)

    def stream(self, key: str, start: int = 0, end: int | None = None) -> Iterator[bytes]:
        path = self._path(key)
        try:
            f = open(path, "rb")
        except FileNotFoundError:
            raise NotFound(key) from None
        return _read_range(f, start, end)

    def list(self, prefix: str) -> list[ObjectInfo]:
        base = self.root / check_key(prefix.rstrip("/")) if prefix else self.root
        if not base.is_dir():
            return []
        items = []
        for path in base.rglob("*"):
            if path.is_file() and not path.name.startswith(".put-"):
                items.append(self.stat(path.relative_to(self.root).as_posix()))
        return sorted(items, key=lambda i: i.key)

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def delete_prefix(self, prefix: str) -> int:
        n = super().delete_prefix(prefix)
        shutil.rmtree(self.root / check_key(prefix.rstrip("/")), ignore_errors=True)
        return n

    def url(self, key: str, filename: str, content_type: str) -> str | None:
        return None

    def check(self) -> None:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=self.root, prefix=".put-"):
                pass
        except OSError as exc:
            raise StorageError(f"storage folder {self.root} is not writable: {exc.strerror}") from None


def _write(f: BinaryIO, data: bytes | IO[bytes]) -> os.stat_result:
    """Write `data` to `f` and close it; the written file's stat."""
    with f:
        if isinstance(data, (bytes, bytearray, memoryview)):
            f.write(data)
        else:
            shutil.copyfileobj(data, f, CHUNK)
        f.flush()
        return os.fstat(f.fileno())


def _disk_full(key: str) -> InsufficientStorage:
    return InsufficientStorage(
        f"the server's disk is full; {key.rsplit('/', 1)[-1]} could not be stored; try again once space has been freed"
    )


def _info(key: str, st: os.stat_result) -> ObjectInfo:
    # Stored objects are never modified in place, so size + mtime identify a version.
    return ObjectInfo(key, st.st_size, f'"{st.st_size:x}-{st.st_mtime_ns:x}"', st.st_mtime)


def _read_range(f: BinaryIO, start: int, end: int | None) -> Iterator[bytes]:
    with f:
        f.seek(start)
        left = None if end is None else end - start + 1
        while left is None or left > 0:
            chunk = f.read(CHUNK if left is None else min(CHUNK, left))
            if not chunk:
                return
            if left is not None:
                left -= len(chunk)
            yield chunk
