"""The control laws of hild behind one interface (:class:`~hild.model.controllers.base.Controller`), by name.

The registry is lazy, like python-can's ``can.interfaces.BACKENDS``: :data:`BACKENDS` maps a name to
``"module:Class"`` and a law's module is imported the first time the name is used. Adding a law is one entry
here, or, without forking, an entry point of another installed package in the group :data:`ENTRY_POINT_GROUP`::

    [project.entry-points."hild.controllers"]
    my-law = "mylab.laws:MyLaw"

The class subclasses :class:`Controller` and declares there what hild needs of it: ``Gains`` (its gains model,
whose field defaults are its default gains), ``SEARCH`` (the tuner's space), ``SCALE`` (the gains a
commissioning experiment scales) and ``SIGNALS``; :class:`Entry` exposes them. Its section in a gains file is its
name with ``-`` as ``_`` (``[my_law]``), needed only in the files that tune it. A shipped name cannot be taken by
an entry point. Only registered names are ever imported: a config names a law, never a module.

A law controls a position or a force (its class's ``mode``). The position laws are :data:`BACKENDS` and the
group :data:`ENTRY_POINT_GROUP`, listed in :data:`NAMES` (what the daemon, ``hild sim``, ``hild tune`` and
commissioning run); the force laws are :data:`FORCE_BACKENDS` and the group :data:`FORCE_ENTRY_POINT_GROUP`,
listed in :data:`FORCE_NAMES` (a :class:`~hild.model.controllers.base.ForceController`, run offline by
``hild simulate`` on a scenario with a specimen). Both are in :data:`REGISTRY`, whose gains sections one file
holds; a class whose ``mode`` is not the one its name is registered under is refused.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Iterator, Mapping
from importlib.metadata import entry_points
from typing import NamedTuple

from pydantic import ValidationError

from hild.errors import ConfigError
from hild.model.controllers.base import Controller, ForceController, Search, Signal
from hild.model.ops import FLOAT, Ops
from hild.model.params import PlantParams
from hild import tables
from hild.tables import Section

#: name -> "module:Class" of the shipped laws.
BACKENDS: dict[str, str] = {
    "pid": "hild.model.controllers.pid:PID",
    "backstepping": "hild.model.controllers.backstepping:Backstepping",
    "eso-bsmc": "hild.model.controllers.eso_bsmc:EsoBsmc",
}
#: name -> "module:Class" of the shipped force laws.
FORCE_BACKENDS: dict[str, str] = {
    "pid-force": "hild.model.controllers.force:PIDForce",
    "eso-force": "hild.model.controllers.force:EsoForce",
}
#: Entry-point group through which other packages add position laws (name = "module:Class").
ENTRY_POINT_GROUP = "hild.controllers"
#: ... and force laws.
FORCE_ENTRY_POINT_GROUP = "hild.force_controllers"
MODES = ("position", "force")


class Entry(NamedTuple):
    """A loaded law: its name, its class and what the class declares (the module doc)."""

    name: str
    cls: type[Controller]
    gains: type[Section]
    section: str  # its section in a gains file
    search: tuple[Search, ...]
    scale: tuple[str, ...]
    signals: tuple[Signal, ...]
    required: tuple[str, ...]  # the gains without a default (a gains file must give them)
    defaults: Section | None  # the law's default gains (its gains model's, validated), or None if a gain is required
    mode: str = "position"  # "position" or "force": what it controls


def section_of(name: str) -> str:
    """The section of controller ``name`` in a gains file."""
    return name.replace("-", "_")


def _targets() -> tuple[dict[str, str], frozenset[str]]:
    """Every law's target, and the names of the force laws among them."""
    shipped = {**BACKENDS, **FORCE_BACKENDS}
    position = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name not in shipped}
    force = {
        ep.name: ep.value
        for ep in entry_points(group=FORCE_ENTRY_POINT_GROUP)
        if ep.name not in shipped and ep.name not in position
    }
    return {**BACKENDS, **position, **FORCE_BACKENDS, **force}, frozenset((*FORCE_BACKENDS, *force))


class Registry(Mapping[str, Entry]):
    """name -> :class:`Entry`, importing a law's module on first use; ``force`` names the force laws (known
    without importing them)."""

    def __init__(self, targets: Mapping[str, str], force: frozenset[str] | set[str] = frozenset()) -> None:
        self._targets = dict(targets)
        self._force = frozenset(force)
        self._loaded: dict[str, Entry] = {}

    def mode_of(self, name: str) -> str:
        """``"force"`` or ``"position"``: what law ``name`` is registered to control (nothing imported)."""
        return "force" if name in self._force else "position"

    def names(self, mode: str) -> tuple[str, ...]:
        """The registered laws of ``mode``, in registry order (nothing imported)."""
        return tuple(n for n in self._targets if self.mode_of(n) == mode)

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
            entry = self._loaded[name] = _load(name, target, self.mode_of(name))
        return entry

    def __iter__(self) -> Iterator[str]:
        return iter(self._targets)

    def __len__(self) -> int:
        return len(self._targets)

    def __contains__(self, name: object) -> bool:
        return name in self._targets


def _load(name: str, target: str, mode: str = "position") -> Entry:
    module, sep, attr = target.partition(":")
    if not sep or not module or not attr:
        raise ConfigError(f"controller {name!r}: target {target!r} is not 'module:Class'")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"controller {name!r}: cannot load {target!r}: {err}") from err
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise ConfigError(f"controller {name!r}: {target!r} is not a Controller subclass")
    if getattr(cls, "mode", None) != mode or (mode == "force") != issubclass(cls, ForceController):
        raise ConfigError(
            f"controller {name!r}: {target!r} controls {getattr(cls, 'mode', None)!r}, registered as a {mode} law "
            f"(a force law subclasses ForceController, mode 'force'; a position law is mode 'position')"
        )
    gains = getattr(cls, "Gains", None)
    if not isinstance(gains, type) or not issubclass(gains, Section):
        raise ConfigError(f"controller {name!r}: {target!r} must set Gains (a gains model, hild.tables.Section)")
    wrong = [a for a in ("SEARCH", "SCALE", "SIGNALS") if not isinstance(getattr(cls, a), tuple)]
    if wrong:
        raise ConfigError(f"controller {name!r}: {target!r}: {', '.join(wrong)} must be a tuple")
    problems = [f"SIGNALS entry {s!r} is not a Signal" for s in cls.SIGNALS if not isinstance(s, Signal)]
    for p in cls.SEARCH:
        if not isinstance(p, Search):
            problems.append(f"SEARCH entry {p!r} is not a Search")
        elif not (_number(p.low) and _number(p.high) and (p.low > 0 or not p.log) and p.low < p.high):
            problems.append(f"SEARCH {p.name!r}: {p.low!r}..{p.high!r} is not a finite range (positive if log)")
    gains_of = [g for p in cls.SEARCH if isinstance(p, Search) for g in p.gains]
    for what, names in (("SEARCH", gains_of), ("SCALE", cls.SCALE)):
        bad = [g for g in names if g not in gains.model_fields]
        problems.extend(f"{what} names {g!r}, not a gain of {gains.__name__}" for g in bad)
    fields = gains.model_fields
    required = tuple(k for k, f in fields.items() if f.is_required())
    defaults = None
    if not required:  # a model's defaults are not validated on construction: check them as a file's values
        try:
            defaults = gains.model_validate({k: f.get_default(call_default_factory=True) for k, f in fields.items()})
        except ValidationError as err:
            problems.extend(f"default {line}" for line in tables.problems(err, gains))
    if problems:
        raise ConfigError(f"controller {name!r} ({target}): " + "; ".join(problems))
    return Entry(name, cls, gains, section_of(name), cls.SEARCH, cls.SCALE, cls.SIGNALS, required, defaults, mode)


def _number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


#: Every known law, shipped and installed, position and force, by name; values are loaded on first access.
REGISTRY = Registry(*_targets())

#: The position laws (what the daemon and the position tools run).
NAMES = REGISTRY.names("position")
#: The force laws.
FORCE_NAMES = REGISTRY.names("force")


def make(name: str, gains: Section, nominal: PlantParams, ts: float, ops: Ops = FLOAT) -> Controller:
    """Build controller ``name`` (a position or a force law) with ``gains`` (its gains model) on the ``nominal``
    model, period ``ts``.

    :class:`~hild.errors.ConfigError` (a ValueError) for an unknown name, listing the known ones.
    """
    entry = REGISTRY[name]
    if not isinstance(gains, entry.gains):
        raise TypeError(f"controller {name!r} needs {entry.gains.__name__}, got {type(gains).__name__}")
    return entry.cls(gains, nominal, ts, ops)  # type: ignore[call-arg]  # each law takes (gains, nominal, ts, ops)


__all__ = ["BACKENDS", "ENTRY_POINT_GROUP", "FORCE_BACKENDS", "FORCE_ENTRY_POINT_GROUP", "FORCE_NAMES", "MODES",
           "NAMES", "REGISTRY", "Controller", "Entry", "ForceController", "Registry", "Search", "Signal", "make",
           "section_of"]  # fmt: skip
