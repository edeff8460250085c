"""API keys: `p3d_<id>_<secret>`, kept as salted SHA-256 hashes in a keys file.

A key is an 8-hex-digit id and 32 random bytes (base64url). The keys file has one
line per key, as `pano3d keys create` prints it:

    <id> sha256:<salt hex>:<digest hex> <name>

(blank lines and lines starting with `#` are ignored). The id is not secret: it names
the key in logs and in job records (`owner`), and finds its line without trying every
hash. SHA-256 rather than a slow password hash: a secret of 256 random bits cannot be
guessed anyway, and a slow hash would add tens of milliseconds to every request; the
salt keeps two lines from ever looking alike. The file is read again when it changes,
so keys are added or revoked (delete the line) without a restart; a file that no
longer parses keeps the keys it had, with an error in the log.
"""

from __future__ import annotations

import base64
import hashlib
import logging
import re
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import Pano3DError

log = logging.getLogger("pano3d.api")

_KEY = re.compile(r"^p3d_([0-9a-f]{8})_([A-Za-z0-9_-]{43})$")
_LINE = re.compile(r"^([0-9a-f]{8}) sha256:([0-9a-f]{32}):([0-9a-f]{64}) ([A-Za-z0-9_.-]{1,64})$")
NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
#: Seconds between checks of the keys file for changes.
RELOAD_INTERVAL = 1.0


@dataclass(frozen=True)
class KeyRecord:
    id: str
    name: str
    salt: bytes
    digest: bytes


def _digest(salt: bytes, secret: str) -> bytes:
    return hashlib.sha256(salt + secret.encode()).digest()


def new_key() -> str:
    secret = base64.urlsafe_b64encode(secrets.token_bytes(32)).rstrip(b"=").decode()
    return f"p3d_{secrets.token_hex(4)}_{secret}"


def hash_line(key: str, name: str) -> str:
    """The keys-file line of `key`."""
    m = _KEY.match(key)
    if not m:
        raise Pano3DError("not an API key of this service (p3d_<8 hex>_<43 characters>)")
    if not NAME.match(name):
        raise Pano3DError(f"key name {name!r} must be 1-64 letters, digits, _ . -")
    salt = secrets.token_bytes(16)
    return f"{m.group(1)} sha256:{salt.hex()}:{_digest(salt, m.group(2)).hex()} {name}"


def parse_keys(text: str, source: str) -> dict[str, KeyRecord]:
    """Key id -> record; Pano3DError naming the first bad line."""
    keys: dict[str, KeyRecord] = {}
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        m = _LINE.match(line)
        if not m and _KEY.match(line):
            raise Pano3DError(
                f"{source} line {number} is an API key itself (the first line of `pano3d keys "
                "create`); only the second line, its hash, belongs in the keys file"
            )
        if not m:
            raise Pano3DError(
                f"{source} line {number} is not '<id> sha256:<salt>:<digest> <name>' as `pano3d keys create` prints it"
            )
        key_id, salt, digest, name = m.groups()
        if key_id in keys:
            raise Pano3DError(f"{source} line {number}: key id {key_id} appears twice")
        keys[key_id] = KeyRecord(key_id, name, bytes.fromhex(salt), bytes.fromhex(digest))
    return keys


class KeyRing:
    """The keys of a keys file (none when `path` is None: the service runs without keys)."""

    def __init__(self, path: Path | None):
        self.path = path
        self._keys: dict[str, KeyRecord] = {}
        self._stamp: tuple[int, int] | None = None
        self._checked = 0.0
        if path is not None:
            self._load(path, self._read_stamp(path))

    @property
    def enabled(self) -> bool:
        return self.path is not None

    def __len__(self) -> int:
        self._maybe_reload()
        return len(self._keys)

    def verify(self, key: str) -> KeyRecord | None:
        """The record of a valid key, else None."""
        m = _KEY.match(key)
        if not m:
            return None
        self._maybe_reload()
        record = self._keys.get(m.group(1))
        if record is None or not secrets.compare_digest(_digest(record.salt, m.group(2)), record.digest):
            return None
        return record

    @staticmethod
    def _read_stamp(path: Path) -> tuple[int, int]:
        try:
            st = path.stat()
        except OSError as exc:
            raise Pano3DError(
                f"keys file {path} cannot be read ({exc.strerror}); create it with "
                "`pano3d keys create | tee /dev/stderr | tail -n 1 >> FILE`"
            ) from None
        return st.st_mtime_ns, st.st_size

    def _load(self, path: Path, stamp: tuple[int, int]) -> None:
        try:
            text = path.read_text()
        except OSError as exc:
            raise Pano3DError(f"keys file {path} cannot be read ({exc.strerror})") from None
        self._keys = parse_keys(text, str(path))
        self._stamp = stamp

    def _maybe_reload(self) -> None:
        now = time.monotonic()
        path = self.path
        if path is None or now - self._checked < RELOAD_INTERVAL:
            return
        self._checked = now
        try:
            stamp = self._read_stamp(path)
            if stamp != self._stamp:
                self._load(path, stamp)
                log.info("keys file %s reloaded: %d keys", self.path, len(self._keys))
        except Pano3DError as exc:
            log.error("%s; keeping the %d keys read before", exc, len(self._keys))
