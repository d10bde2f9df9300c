"""Shared fixtures: the shipped scenarios, gains and DBC, loaded once per session.

Imports of the project happen inside the fixtures: the kernel-CAN tests run in a VM where every import costs
15-25x, and they need none of this.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

DBC_PATH = Path(__file__).resolve().parents[1] / "configs" / "hild.dbc"

# A shell without job control starts a background command with SIGINT ignored, and an ignored signal stays
# ignored across exec: the children the tests stop with SIGINT (python-can's logger, which closes its file on
# it) would then never stop. The tests' processes start with SIGINT at Python's own handler, as from a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

#: Session fixtures that cost seconds each (a 20 s excitation simulated, then identified). Under pytest-xdist
#: every worker that runs a test using one sets it up again, so their tests are kept on one worker.
SHARED_SESSION_FIXTURES = frozenset({"realistic_recording", "realistic_identified", "flow2_identified"})


def pytest_configure(config: pytest.Config) -> None:
    """Hypothesis without its per-example deadline (200 ms of wall time, which a host that stalls a process for
    100 ms breaks on a property that holds); ``HYPOTHESIS_PROFILE=ci`` draws fewer examples where a test does
    not set its own number. Nothing is imported when the plugin is off (the VM runs use ``-p no:hypothesispytest``).
    """
    if not config.pluginmanager.has_plugin("hypothesispytest"):
        return
    from hypothesis import settings

    settings.register_profile("hild", deadline=None)
    settings.register_profile("ci", deadline=None, max_examples=30)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "hild"))


def pytest_sessionstart(session: pytest.Session) -> None:
    """Where ``PYTHONDONTWRITEBYTECODE`` is set, no interpreter writes the bytecode of the project's modules, so
    every child a test starts (a ``hild sim``, a ``hild ctl``, an emulator: several hundred in a run) compiles
    them from source again, 0.1 s of CPU each. They are compiled once here, before the workers start, into the
    tree's own ``__pycache__`` folders (ignored by git); the setting stops writing, not reading. Once per run:
    on the controller of an xdist run, or the one process of a run without it."""
    if not os.environ.get("PYTHONDONTWRITEBYTECODE") or hasattr(session.config, "workerinput"):
        return
    import compileall

    root = DBC_PATH.parents[1]
    for package in ("hild", "drivers", "sim_target"):
        compileall.compile_dir(root / package, quiet=1)


def _xdist_group(item: pytest.Item) -> str | None:
    """The worker group of a test: one for the users of :data:`SHARED_SESSION_FIXTURES`; a module's own for a
    test using a module-scoped fixture (run once for the module, e.g. one daemon run several tests assert on);
    None (any worker) otherwise."""
    names = set(getattr(item, "fixturenames", ()))
    if names & SHARED_SESSION_FIXTURES:
        return "ident-recordings"
    info = getattr(item, "_fixtureinfo", None)
    defs = getattr(info, "name2fixturedefs", {})
    if any(d and d[-1].scope == "module" for n, d in defs.items() if n in names):
        return item.nodeid.split("::", 1)[0]
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist (``--dist loadgroup``, pyproject's addopts) an expensive shared set-up runs once: the
    tests sharing it go to one worker (:func:`_xdist_group`). Without xdist the marker is inert."""
    for item in items:
        group = _xdist_group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(scope="session", autouse=True)
def runtime_dir_of_this_worker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """``XDG_RUNTIME_DIR`` of this worker's own: ``hild run``, ``hild sim --ctl`` and ``hild ctl`` put and look
    for a rig's control socket in ``$XDG_RUNTIME_DIR/hild/<rig>.sock`` (``hild.paths.runtime_dir``, when
    ``/run/hild`` is not writable), so two workers (or two runs on one host) each running the ``sim`` rig would
    otherwise share ``/tmp/hild-<uid>/sim.sock``. Processes the tests start inherit it; a test may set its own."""
    previous = os.environ.get("XDG_RUNTIME_DIR")
    path = tmp_path_factory.mktemp("xdg-runtime")
    path.chmod(0o700)
    os.environ["XDG_RUNTIME_DIR"] = str(path)
    try:
        yield path
    finally:
        if previous is None:
            os.environ.pop("XDG_RUNTIME_DIR", None)
        else:
            os.environ["XDG_RUNTIME_DIR"] = previous


@pytest.fixture(scope="session")
def protocol() -> Any:
    from drivers.codec import Protocol

    return Protocol.load(DBC_PATH)


@pytest.fixture(scope="session")
def realistic() -> Any:
    from hild.model.scenario import load_scenario

    return load_scenario("realistic")


@pytest.fixture(scope="session")
def paper() -> Any:
    from hild.model.scenario import load_scenario

    return load_scenario("paper")


@pytest.fixture(scope="session")
def tuned() -> Any:
    from hild.model.gains import load_gains

    return load_gains("tuned")


# -- commissioning: recordings of 20 s excitations with known true plants, and their identification ----------


@pytest.fixture(scope="session")
def realistic_recording() -> Any:
    from tests.ident_support import record

    return record("realistic")


@pytest.fixture(scope="session")
def realistic_identified(realistic_recording: Any) -> Any:
    from hild.commission.identify import identify

    sc, rec = realistic_recording
    return identify(rec, sc.nominal)


@pytest.fixture(scope="session")
def flow2_identified() -> Any:
    from hild.commission.identify import identify
    from tests.ident_support import record

    sc, rec = record("flow2")
    return sc, identify(rec, sc.nominal)
