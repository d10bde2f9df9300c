"""What keeps tests apart when pytest-xdist runs them in several worker processes at once.

Each worker is a process of its own, with ``PYTEST_XDIST_WORKER`` (``gw0``, ``gw1``, ...) and
``PYTEST_XDIST_WORKER_COUNT`` in its environment (the processes a test starts inherit both). Without xdist
(``-n0``, ``-p no:xdist``, a VM run) there is one worker, index 0.

* :func:`free_port`: a loopback TCP port for a Zenoh endpoint, a viewer or a router. The kernel picks it
  (bind to port 0: free at that moment, and from the ephemeral range, so another run's fixed ports are not
  hit); of the kernel's picks a worker takes only those of its own residue class, so two workers of one run
  never hand out the same port, and no worker hands out one port twice.
* :func:`hold_other_threads` / :func:`release_other_threads`: a process-wide count (``sys.getallocatedblocks``, ``tracemalloc``, ``gc.get_count``)
  measured while no other thread runs Python code: an xdist worker has a thread of its own (execnet's, which
  takes the controller's messages at any moment) and its allocations would be counted as the test's.
* :func:`unique_name`: a name no other worker or run on this host uses at the same time, for what is shared
  across processes by name: rig names behind a lock or an abstract socket (``BusLock`` names the lock by
  interface and channel), socketcan channels, network namespaces, files outside ``tmp_path``.

``tmp_path`` is already per worker (each worker has its own base temporary folder); the ``virtual`` CAN
interface is per process, so a channel name needs :func:`unique_name` only when a test shares it across
processes. A network namespace (``tests/netns.py``) is private to the test that made it, so the multicast
group inside it needs no per-worker value.
"""

from __future__ import annotations

import itertools
import os
import socket
import sys
import time

_handed_out: set[int] = set()
_counter = itertools.count()

#: Kernel picks tried before :func:`free_port` gives up (each matches with probability 1/workers).
_TRIES = 10_000


def worker() -> tuple[int, int]:
    """(this worker's index, the number of workers): (0, 1) when xdist is not running the tests."""
    name = os.environ.get("PYTEST_XDIST_WORKER", "")
    try:
        count = max(int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")), 1)
    except ValueError:
        count = 1
    index = int(name[2:]) if name.startswith("gw") and name[2:].isdigit() else 0
    return index % count, count


def worker_tag() -> str:
    """``gw0``, ``gw1``, ... under xdist; ``main`` without it."""
    return os.environ.get("PYTEST_XDIST_WORKER", "") or "main"


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago and that no other worker of this run hands out.

    The kernel's bind(0) picks lean to odd ports, so the residue is taken of ``port // 2``.
    """
    index, count = worker()
    for _ in range(_TRIES):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            port = int(s.getsockname()[1])
        if (port // 2) % count == index and port not in _handed_out:
            _handed_out.add(port)
            return port
    raise RuntimeError(f"no free port of worker {index} of {count} in {_TRIES} picks of the kernel's")


def hold_other_threads(seconds: float = 60.0) -> float:
    """Keep the GIL on the calling thread for up to ``seconds`` unless it blocks (another thread waiting for the
    GIL asks for it only after the switch interval, set here to ``seconds``); returns the interval to give back
    to :func:`release_other_threads`. Only around code that never waits on another thread while it holds the GIL,
    and against threads that block now and then (execnet's waits on its pipe); one that never blocks keeps the
    GIL for ``seconds`` once it has it.

    Two calls, not a ``with`` block: on Python 3.11 the calls inside a ``with`` block allocate 64-90 B that
    tracemalloc counts (seen in ``test_e2e``'s 64 B bound)."""
    previous = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    time.sleep(0.01)  # a thread already waiting on the old interval runs now, up to its next blocking call
    return previous


def release_other_threads(previous: float) -> None:
    """Give the switch interval :func:`hold_other_threads` returned back."""
    sys.setswitchinterval(previous)


def unique_name(tag: str, limit: int = 64) -> str:
    """``tag-WORKER-PID-N``: unique across workers, runs and calls; at most ``limit`` characters (the tag is
    cut first; socketcan names allow 15, network namespace names about 255)."""
    suffix = f"-{worker_tag()}-{os.getpid()}-{next(_counter)}"
    if len(suffix) >= limit:
        suffix = f"-{os.getpid() % 10**6}{next(_counter)}"
    return tag[: max(limit - len(suffix), 0)] + suffix
