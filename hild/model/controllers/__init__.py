"""The control laws of hild behind one interface (:class:`~hild.model.controllers.base.Controller`), by name."""

from __future__ import annotations

from typing import Any

from hild.model.controllers.backstepping import Backstepping, BacksteppingGains
from hild.model.controllers.base import SIGNALS, Controller
from hild.model.controllers.eso_bsmc import EsoBsmc, EsoBsmcGains
from hild.model.controllers.pid import PID, PIDGains
from hild.model.ops import FLOAT, Ops
from hild.model.params import PlantParams
from hild.tables import Section

#: name -> (controller class, gains dataclass, section name in a gains file)
REGISTRY: dict[str, tuple[type[Controller], type[Section], str]] = {
    "pid": (PID, PIDGains, "pid"),
    "backstepping": (Backstepping, BacksteppingGains, "backstepping"),
    "eso-bsmc": (EsoBsmc, EsoBsmcGains, "eso_bsmc"),
}

NAMES = tuple(REGISTRY)


def make(name: str, gains: Any, nominal: PlantParams, ts: float, ops: Ops = FLOAT) -> Controller:
    """Build controller ``name`` with ``gains`` (its gains dataclass) on the ``nominal`` model, period ``ts``."""
    try:
        cls, gains_cls, _ = REGISTRY[name]
    except KeyError as err:
        raise ValueError(f"unknown controller {name!r}: expected one of {', '.join(NAMES)}") from err
    if not isinstance(gains, gains_cls):
        raise TypeError(f"controller {name!r} needs {gains_cls.__name__}, got {type(gains).__name__}")
    return cls(gains, nominal, ts, ops)  # type: ignore[call-arg,arg-type]


__all__ = [
    "NAMES",
    "PID",
    "REGISTRY",
    "SIGNALS",
    "Backstepping",
    "BacksteppingGains",
    "Controller",
    "EsoBsmc",
    "EsoBsmcGains",
    "PIDGains",
    "make",
]
