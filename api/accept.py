"""Sharing new connections evenly among the API processes of one `pano3d serve`.

The processes of `--api-workers N` accept from one listening socket. Each is woken for
every new connection, and asyncio's own loop accepts all that are waiting in one go, so
whichever process the scheduler ran first took them: 50 keep-alive clients were seen
split 45 / 5, and every request on the busier process waited behind the others
(docs/benchmarks.md). Here each process writes how many connections it holds to a small
shared file (`ConnectionBoard`), and on a wake-up takes only its share of those held plus
those waiting (the accept queue's length, from Linux's TCP_INFO), leaving the rest to the
processes that hold fewer. Connections still waiting `ACCEPT_FALLBACK` seconds later are
taken by whoever sees them, so a busy or stuck process delays a new connection by that
much at most.
"""

from __future__ import annotations

import asyncio
import fcntl
import logging
import mmap
import os
import socket
import struct
from pathlib import Path
from typing import Any

log = logging.getLogger("pano3d.api")
#: Environment variable naming the board file, set by `pano3d serve` for its API processes.
BOARD_ENV = "PANO3D_CONNECTION_BOARD"
#: Seconds before a process takes connections left to others that did not take them.
ACCEPT_FALLBACK = 0.005
_SLOT = struct.Struct("=qq")  # (pid, connections held); pid 0: a free slot
_HELD = struct.Struct("=q")  # a slot's second field


class ConnectionBoard:
    """Connections held by each API process, one `(pid, held)` slot per process, in a
    file every process maps. Slots are claimed under a file lock; a slot of a process
    that has died is taken over by the next process that claims one."""

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_RDWR)
        self._map = mmap.mmap(self._fd, os.fstat(self._fd).st_size)
        self.slots = len(self._map) // _SLOT.size
        self._mine: int | None = None

    @staticmethod
    def create(path: Path, slots: int) -> None:
        """A new, empty board for up to `slots` processes at `path` (its folder made)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(bytes(_SLOT.size * slots))

    def claim(self, pid: int) -> None:
        """Take a free slot (or a dead process's) for `pid`; RuntimeError when none is left."""
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            for i in range(self.slots):
                owner, _ = _SLOT.unpack_from(self._map, i * _SLOT.size)
                if owner == 0 or not _alive(owner):
                    _SLOT.pack_into(self._map, i * _SLOT.size, pid, 0)
                    self._mine = i
                    return
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        raise RuntimeError(f"the connection board has no free slot of {self.slots}")

    def release(self) -> None:
        """Give this process's slot back."""
        if self._mine is not None:
            _SLOT.pack_into(self._map, self._mine * _SLOT.size, 0, 0)
            self._mine = None

    @property
    def claimed(self) -> bool:
        return self._mine is not None

    def publish(self, held: int) -> None:
        """Record that this process holds `held` connections."""
        if self._mine is not None:
            _HELD.pack_into(self._map, self._mine * _SLOT.size + _HELD.size, held)

    def others(self) -> list[int]:
        """Connections held by each other live process."""
        found = []
        for i in range(self.slots):
            if i != self._mine:
                owner, held = _SLOT.unpack_from(self._map, i * _SLOT.size)
                if owner and _alive(owner):
                    found.append(held)
        return found

    def close(self) -> None:
        self._map.close()
        os.close(self._fd)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def accept_queue_length(sock: socket.socket) -> int | None:
    """Connections waiting to be accepted on the listening `sock` (Linux: TCP_INFO's
    `tcpi_unacked` of a listening socket); None where that cannot be read."""
    try:
        info = sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 104)
    except (AttributeError, OSError):
        return None
    return struct.unpack_from("=I", info, 24)[0] if len(info) >= 28 else None


def share(held: int, others: list[int], waiting: int) -> int:
    """How many of `waiting` connections a process holding `held` takes, when the other
    processes hold `others`: enough to reach an even share of all, at least none."""
    if not others:
        return waiting
    total = held + sum(others) + waiting
    return max(0, min(waiting, -(-total // (len(others) + 1)) - held))


class BalancedAcceptLoop(asyncio.SelectorEventLoop):
    """asyncio's event loop, accepting only this process's share of new connections
    (module docstring). Without a board (`BOARD_ENV` unset) it accepts as asyncio does.

    It overrides asyncio's private `_accept_connection` (CPython 3.11, which pyproject
    pins) and reads the server's `_active_count`; where either is missing it falls back
    to asyncio's own accepting."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        path = os.environ.get(BOARD_ENV)
        self._board = ConnectionBoard(Path(path)) if path else None
        self._starting: set[asyncio.Task[Any]] = set()  # accepted, transport not made yet

    def close(self) -> None:
        if self._board is not None:
            self._board.release()
            self._board.close()
            self._board = None
        super().close()

    def _accept_connection(
        self,
        protocol_factory: Any,
        sock: Any,
        sslcontext: Any = None,
        server: Any = None,
        backlog: int = 100,
        *args: Any,
    ) -> None:
        board = self._board
        if board is None or not hasattr(server, "_active_count"):
            super()._accept_connection(protocol_factory, sock, sslcontext, server, backlog, *args)  # type: ignore[misc]
            return
        try:
            self._take_share(board, protocol_factory, sock, sslcontext, server, backlog, *args)
        except Exception:  # the board broken: accepting as asyncio does keeps the API up
            self._give_up_board()
            fd, again = sock.fileno(), self._accept_connection
            self._add_reader(fd, again, protocol_factory, sock, sslcontext, server, backlog, *args)  # type: ignore[attr-defined]

    def _take_share(
        self,
        board: ConnectionBoard,
        protocol_factory: Any,
        sock: Any,
        sslcontext: Any,
        server: Any,
        backlog: int,
        *args: Any,
        at_least: int = 0,
    ) -> None:
        if not board.claimed:  # on the first wake-up, once this process is serving
            board.claim(os.getpid())
            self._publish_on_close(server)
        held = self._held(server)
        board.publish(held)
        waiting = accept_queue_length(sock)
        take = share(held, board.others(), waiting) if waiting is not None else backlog
        if max(take, at_least) == 0 and waiting:
            # The others' turn. Counts read a moment apart can make every process leave them
            # to another: after the fallback this one takes at least one, and looks again.
            fd = sock.fileno()
            self._remove_reader(fd)  # type: ignore[attr-defined]
            self.call_later(ACCEPT_FALLBACK, self._fallback, protocol_factory, sock, sslcontext, server, backlog, *args)
            return
        self._accept(max(take, at_least, 1), protocol_factory, sock, sslcontext, server, backlog, *args)

    def _held(self, server: Any) -> int:
        """Connections this process holds: `server`'s, and those accepted whose transport
        is not made yet (asyncio counts a connection only from then)."""
        return int(server._active_count) + len(self._starting)

    def _give_up_board(self) -> None:
        log.exception("sharing connections failed; this API process accepts them as asyncio does from now on")
        self._board = None

    def _publish_on_close(self, server: Any) -> None:
        """Publish this process's count when one of `server`'s connections closes too, so
        that other processes never share out new connections by an old count of this one."""
        detach = getattr(server, "_detach", None)
        if detach is None:
            return

        def detach_and_publish() -> None:
            detach()
            if self._board is not None:
                self._board.publish(self._held(server))

        server._detach = detach_and_publish

    def _fallback(
        self, protocol_factory: Any, sock: Any, sslcontext: Any, server: Any, backlog: int, *args: Any
    ) -> None:
        if not server.is_serving():  # closed while waiting: the socket is gone
            return
        again = self._accept_connection
        self._add_reader(sock.fileno(), again, protocol_factory, sock, sslcontext, server, backlog, *args)  # type: ignore[attr-defined]
        if self._board is None:  # given up meanwhile: asyncio's accepting from the next wake-up
            return
        try:
            self._take_share(self._board, protocol_factory, sock, sslcontext, server, backlog, *args, at_least=1)
        except Exception:
            self._give_up_board()

    def _accept(self, n: int, protocol_factory: Any, sock: Any, sslcontext: Any, server: Any, *rest: Any) -> None:
        """Accept up to `n` waiting connections as asyncio does (its errors handled by it)."""
        for _ in range(n):
            try:
                conn, addr = sock.accept()
                conn.setblocking(False)
            except (BlockingIOError, InterruptedError, ConnectionAbortedError):
                break
            except OSError:  # out of file descriptors and the like: asyncio's own handling
                super()._accept_connection(protocol_factory, sock, sslcontext, server, *rest)  # type: ignore[misc]
                break
            task = self.create_task(
                self._accept_connection2(protocol_factory, conn, {"peername": addr}, sslcontext, server, *rest[1:])  # type: ignore[attr-defined]
            )
            self._starting.add(task)
            task.add_done_callback(self._starting.discard)
        if self._board is not None:
            self._board.publish(self._held(server))
