"""The control laws of hild behind one interface (:class:`~hild.model.controllers.base.Controller`), by name.

The registry is lazy, like python-can's ``can.interfaces.BACKENDS``: :data:`BACKENDS` maps a name to
``"module:Class"`` and a law's module is imported the first time the name is used. Adding a law is one entry
here, or, without forking, an entry point of another installed package in the group :data:`ENTRY_POINT_GROUP`::

    [project.entry-points."hild.controllers"]
    my-law = "mylab.laws:MyLaw"

The class subclasses :class:`Controller` and sets ``name``, ``Gains`` (its gains model, a ``hild.tables.Section``),
``gains_section`` (its section of a gains file, which every gains file then needs) and ``SIGNALS``. A shipped
name cannot be taken by an entry point. Only registered names are ever imported: a config names a law, never a
module.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from importlib.metadata import entry_points
from typing import Any, NamedTuple

from hild.errors import ConfigError
from hild.model.controllers.base import Controller, Signal
from hild.model.ops import FLOAT, Ops
from hild.model.params import PlantParams
from hild.tables import Section

#: name -> "module:Class" of the shipped laws.
BACKENDS: dict[str, str] = {
    "pid": "hild.model.controllers.pid:PID",
    "backstepping": "hild.model.controllers.backstepping:Backstepping",
    "eso-bsmc": "hild.model.controllers.eso_bsmc:EsoBsmc",
}
#: Entry-point group through which other packages add laws (name = "module:Class").
ENTRY_POINT_GROUP = "hild.controllers"


class Entry(NamedTuple):
    """A loaded registry entry: the controller class, its gains model, its section in a gains file."""

    cls: type[Controller]
    gains: type[Section]
    section: str


def _targets() -> dict[str, str]:
    targets = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name not in BACKENDS}
    return {**BACKENDS, **targets}


class Registry(Mapping[str, Entry]):
    """name -> :class:`Entry`, importing a law's module on first use."""

    def __init__(self, targets: Mapping[str, str]) -> None:
        self._targets = dict(targets)
        self._loaded: dict[str, Entry] = {}

    @property
    def targets(self) -> dict[str, str]:
        """name -> "module:Class" (nothing imported)."""
        return dict(self._targets)

    def __getitem__(self, name: str) -> Entry:
        entry = self._loaded.get(name)
        if entry is None:
            try:
                target = self._targets[name]
            except KeyError as err:
                raise ConfigError(f"unknown controller {name!r}: expected one of {', '.join(self._targets)}") from err
            entry = self._loaded[name] = _load(name, target)
        return entry

    def __iter__(self) -> Iterator[str]:
        return iter(self._targets)

    def __len__(self) -> int:
        return len(self._targets)

    def __contains__(self, name: object) -> bool:
        return name in self._targets


def _load(name: str, target: str) -> Entry:
    module, sep, attr = target.partition(":")
    if not sep or not module or not attr:
        raise ConfigError(f"controller {name!r}: target {target!r} is not 'module:Class'")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"controller {name!r}: cannot load {target!r}: {err}") from err
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise ConfigError(f"controller {name!r}: {target!r} is not a Controller subclass")
    gains = getattr(cls, "Gains", None)
    if not isinstance(gains, type) or not issubclass(gains, Section) or not cls.gains_section:
        raise ConfigError(
            f"controller {name!r}: {target!r} must set Gains (a gains model, hild.tables.Section) and gains_section"
        )
    for sig in cls.SIGNALS:
        if not isinstance(sig, Signal):
            raise ConfigError(f"controller {name!r}: SIGNALS entry {sig!r} is not a Signal")
    return Entry(cls, gains, cls.gains_section)


#: Every known law, shipped and installed, by name; values are loaded on first access.
REGISTRY = Registry(_targets())

NAMES = tuple(REGISTRY)


def make(name: str, gains: Any, nominal: PlantParams, ts: float, ops: Ops = FLOAT) -> Controller:
    """Build controller ``name`` with ``gains`` (its gains dataclass) on the ``nominal`` model, period ``ts``.

    :class:`~hild.errors.ConfigError` (a ValueError) for an unknown name, listing the known ones.
    """
    cls, gains_cls, _ = REGISTRY[name]
    if not isinstance(gains, gains_cls):
        raise TypeError(f"controller {name!r} needs {gains_cls.__name__}, got {type(gains).__name__}")
    return cls(gains, nominal, ts, ops)  # type: ignore[call-arg,arg-type]  # each law takes (gains, nominal, ts, ops)


def __getattr__(name: str) -> Any:
    """The shipped classes by their names (``controllers.PID``, ``controllers.EsoBsmcGains``), loaded lazily."""
    lazy = {
        "PID": ("pid", "PID"),
        "PIDGains": ("pid", "PIDGains"),
        "Backstepping": ("backstepping", "Backstepping"),
        "BacksteppingGains": ("backstepping", "BacksteppingGains"),
        "EsoBsmc": ("eso_bsmc", "EsoBsmc"),
        "EsoBsmcGains": ("eso_bsmc", "EsoBsmcGains"),
    }
    if name in lazy:
        module, attr = lazy[name]
        return getattr(importlib.import_module(f"{__name__}.{module}"), attr)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "BACKENDS",
    "ENTRY_POINT_GROUP",
    "NAMES",
    "PID",
    "REGISTRY",
    "Backstepping",
    "BacksteppingGains",
    "Controller",
    "Entry",
    "EsoBsmc",
    "EsoBsmcGains",
    "PIDGains",
    "Registry",
    "Signal",
    "make",
]
