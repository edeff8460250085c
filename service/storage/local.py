"""The local-filesystem storage backend: files under a root folder."""

from __future__ import annotations

import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, BinaryIO, TypeVar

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

T = TypeVar("T")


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
        fd, tmp = _in_folder(path, lambda: tempfile.mkstemp(dir=os.path.dirname(path), prefix=".put-"))
        # The rename keeps size and mtime.
        return _info(key, _write(key, os.fdopen(fd, "wb"), tmp, data, then=lambda: os.replace(tmp, path)))

    def put_new(self, key: str, data: bytes | IO[bytes]) -> ObjectInfo:
        # Written in place: no temp file and rename (half of put's cost for small files).
        path = str(self._path(key))
        return _info(key, _write(key, _in_folder(path, lambda: open(path, "xb")), path, data))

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


def _in_folder(path: str, create: Callable[[], T]) -> T:
    """create() a file at `path`, making its folder first when that is missing."""
    try:
        return create()
    except FileNotFoundError:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        return create()


def _write(
    key: str, f: BinaryIO, at: str, data: bytes | IO[bytes], then: Callable[[], None] | None = None
) -> os.stat_result:
    """Write `data` to `f`, the new file at `at`, close it and run `then`; the written
    file's stat. Any failure removes the file at `at`; a full disk is InsufficientStorage."""
    try:
        with f:
            if isinstance(data, (bytes, bytearray, memoryview)):
                f.write(data)
            else:
                shutil.copyfileobj(data, f, CHUNK)
            f.flush()
            written = os.fstat(f.fileno())
        if then is not None:
            then()
    except BaseException as exc:
        Path(at).unlink(missing_ok=True)
        if is_disk_full(exc):
            raise _disk_full(key) from None
        raise
    return written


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
