"""The suite runs in several pytest-xdist workers at once: two workers never hand out one port or one name."""

from __future__ import annotations

import socket
import sys
import threading
import time

import pytest

from tests import worker_support
from tests.worker_support import free_port, hold_other_threads, release_other_threads, unique_name, worker


def _as_worker(monkeypatch: pytest.MonkeyPatch, index: int | None, count: int) -> None:
    if index is None:
        monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)
        monkeypatch.delenv("PYTEST_XDIST_WORKER_COUNT", raising=False)
    else:
        monkeypatch.setenv("PYTEST_XDIST_WORKER", f"gw{index}")
        monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", str(count))


def test_the_worker_is_read_from_xdist_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    _as_worker(monkeypatch, None, 1)
    assert worker() == (0, 1)
    _as_worker(monkeypatch, 2, 3)
    assert worker() == (2, 3)
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "many")
    assert worker() == (0, 1)


@pytest.mark.parametrize("count", [2, 3])
def test_workers_hand_out_disjoint_ports_that_are_free(monkeypatch: pytest.MonkeyPatch, count: int) -> None:
    monkeypatch.setattr(worker_support, "_handed_out", set())
    by_worker: list[set[int]] = []
    for index in range(count):
        _as_worker(monkeypatch, index, count)
        ports = {free_port() for _ in range(40)}
        assert len(ports) == 40  # never the same port twice from one worker
        assert all((p // 2) % count == index for p in ports)
        by_worker.append(ports)
    for i in range(count):
        for j in range(i + 1, count):
            assert not by_worker[i] & by_worker[j]
    with socket.socket() as s:  # what it hands out can be listened on
        s.bind(("127.0.0.1", by_worker[0].pop()))
        s.listen()


def test_unique_names_differ_across_workers_and_calls_and_fit_their_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    _as_worker(monkeypatch, 0, 2)
    a, b = unique_name("rig"), unique_name("rig")
    _as_worker(monkeypatch, 1, 2)
    c = unique_name("rig")
    assert len({a, b, c}) == 3 and a.startswith("rig-gw0-") and c.startswith("rig-gw1-")
    assert all(len(unique_name("vcan-a-long-tag", limit=15)) <= 15 for _ in range(5))
    assert len({unique_name("vcan", limit=15) for _ in range(5)}) == 5


def test_held_other_threads_run_no_python_code_until_released() -> None:
    """What keeps an xdist worker's own thread (execnet's) out of a measured allocation count."""
    count = [0]
    stop = threading.Event()

    def other() -> None:  # as execnet's thread: it blocks (on its pipe there, on a sleep here) between steps
        while not stop.is_set():
            count[0] += 1
            time.sleep(0.0005)

    thread = threading.Thread(target=other, daemon=True)
    thread.start()
    while count[0] == 0:
        time.sleep(0.001)
    previous = sys.getswitchinterval()
    held = hold_other_threads()
    try:
        seen = count[0]
        t_end = time.perf_counter() + 0.2
        while time.perf_counter() < t_end:  # busy, never blocking: the GIL stays here
            pass
        ran = count[0] - seen
    finally:
        release_other_threads(held)
    stop.set()
    thread.join(timeout=10)
    assert ran == 0 and held == previous and sys.getswitchinterval() == previous
