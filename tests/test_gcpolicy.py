"""LoopGc applies and undoes the garbage-collector policy and reports cycles the loop left."""

from __future__ import annotations

import gc
from collections.abc import Iterator

import pytest

from hild.errors import ConfigError
from hild.host.gcpolicy import GcPolicy, LoopGc


@pytest.fixture(autouse=True)
def _restore_gc() -> Iterator[None]:
    enabled = gc.isenabled()
    yield
    gc.unfreeze()
    if enabled:
        gc.enable()
    else:
        gc.disable()


def _make_cycles(n: int) -> None:
    for _ in range(n):
        a: dict[str, object] = {}
        a["self"] = a


def test_freeze_disable_inside_and_restored_after() -> None:
    gc.enable()
    with LoopGc(GcPolicy.FREEZE_DISABLE) as policy:
        assert not gc.isenabled()
        assert policy.frozen > 1000  # the test process's heap (a frozen object freed since lowers the count)
        assert policy.frozen * 0.99 < gc.get_freeze_count() <= policy.frozen
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_freeze_keeps_collections_on_over_new_objects() -> None:
    gc.enable()
    with LoopGc("freeze", collect_on_exit=False) as policy:
        assert gc.isenabled() and policy.frozen > 1000
        assert policy.frozen * 0.99 < gc.get_freeze_count() <= policy.frozen
    assert policy.garbage_found is None


def test_a_collector_disabled_before_stays_disabled() -> None:
    gc.disable()
    with LoopGc("freeze+disable"):
        assert not gc.isenabled()
    assert not gc.isenabled()


def test_default_changes_nothing() -> None:
    gc.enable()
    with LoopGc("default", collect_on_exit=False) as policy:
        assert gc.isenabled() and gc.get_freeze_count() == 0 and policy.frozen == 0


def test_exit_collection_counts_the_cycles_the_loop_made() -> None:
    gc.enable()
    with LoopGc("freeze+disable") as policy:
        _make_cycles(50)
    assert policy.garbage_found is not None and policy.garbage_found >= 50
    with LoopGc("freeze+disable") as clean:
        [object() for _ in range(50)]  # no cycles: freed by reference counting
    assert clean.garbage_found == 0


def test_restore_is_idempotent_and_unknown_policy_is_named() -> None:
    policy = LoopGc("freeze+disable", collect_on_exit=False)
    with policy:
        pass
    policy.restore()
    assert gc.get_freeze_count() == 0
    with pytest.raises(ConfigError, match=r"'off'.*'freeze\+disable'"):
        LoopGc("off")
