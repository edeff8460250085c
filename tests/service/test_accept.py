"""api.accept: the connection board shared by API processes, and each one's share."""

from __future__ import annotations

import multiprocessing
import os
import socket
import sys
import time

import pytest

from api.accept import ConnectionBoard, accept_queue_length, share


@pytest.mark.parametrize(
    ("held", "others", "waiting", "taken"),
    [
        (0, [], 7, 7),  # alone: everything
        (0, [0], 50, 25),  # two idle processes, a burst: half each
        (0, [0, 0, 0], 50, 13),  # four: the share rounded up, so none is left over
        (5, [4], 1, 0),  # the other holds fewer: it takes the next one
        (4, [5], 1, 1),
        (4, [4], 1, 1),  # a tie: either may take it (the other then finds none waiting)
        (0, [30], 10, 10),  # far below the others: all that wait, no more
        (30, [0], 10, 0),
        (12, [10, 11], 6, 1),  # (12 + 21 + 6) / 3 = 13
    ],
)
def test_a_process_takes_its_share_of_held_and_waiting_connections(held, others, waiting, taken):
    assert share(held, others, waiting) == taken


def _claim_and_wait(path, ready, done) -> None:
    board = ConnectionBoard(path)
    board.claim(multiprocessing.current_process().pid)
    board.publish(7)
    ready.set()
    done.wait(30)


def test_the_board_shows_each_live_process_and_frees_a_dead_ones_slot(tmp_path):
    path = tmp_path / "board.bin"
    ConnectionBoard.create(path, 2)
    ctx = multiprocessing.get_context("spawn")
    ready, done = ctx.Event(), ctx.Event()
    other = ctx.Process(target=_claim_and_wait, args=(path, ready, done))
    other.start()
    try:
        assert ready.wait(60)
        mine = ConnectionBoard(path)
        assert mine.others() == [7]  # before claiming: every claimed slot is another's
        mine.claim(os.getpid())
        mine.publish(3)
        assert mine.others() == [7]
        third = ConnectionBoard(path)
        with pytest.raises(RuntimeError, match="no free slot of 2"):
            third.claim(os.getpid())
    finally:
        done.set()
        other.join(30)
    assert mine.others() == []  # the other process has exited: its count no longer counts
    third.claim(os.getpid())  # and its slot is free for the process that replaces it
    third.publish(1)
    assert mine.others() == [1]
    mine.release()
    assert third.others() == []
    for board in (mine, third):
        board.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="TCP_INFO of a listening socket is Linux's")
def test_the_accept_queue_length_counts_connections_not_yet_accepted():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(16)
        assert accept_queue_length(server) == 0
        clients = [socket.create_connection(server.getsockname()) for _ in range(3)]
        time.sleep(0.1)  # the handshakes complete in the kernel
        assert accept_queue_length(server) == 3
        server.accept()[0].close()
        assert accept_queue_length(server) == 2
        for c in clients:
            c.close()
