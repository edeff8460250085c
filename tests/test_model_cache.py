"""models.cache: the one per-process cache of loaded models that every loader uses."""

from __future__ import annotations

import threading
import time

import pytest

from models.cache import ModelCache, torch_device


def test_two_threads_asking_for_one_model_load_it_once():
    cache, calls = ModelCache(), []

    def load():
        calls.append(1)
        time.sleep(0.05)  # long enough for the other thread to ask meanwhile
        return object()

    got = []
    threads = [threading.Thread(target=lambda: got.append(cache.get_or_load("k", load))) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and got[0] is got[1]


def test_keep_bounds_the_entries_and_a_failed_load_leaves_none():
    cache = ModelCache(keep=1)
    cache.get_or_load("a", lambda: 1)
    assert cache.get_or_load("b", lambda: 2) == 2 and dict(cache) == {"b": 2}

    def broken():
        raise RuntimeError("truncated file")

    with pytest.raises(RuntimeError):
        cache.get_or_load("c", broken)
    assert "c" not in cache


def test_the_device_of_a_name_is_a_torch_device():
    assert str(torch_device("cpu")) == "cpu"
