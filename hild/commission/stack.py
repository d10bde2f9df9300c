"""Several gain vectors of one control law as one vectorised controller, to evaluate candidates side by side.

A law built with ``ARRAY`` broadcasts over the plants of a batch; its gains and the constants it derives from
them at construction (observer matrices unpacked into floats, ``k1``, ``rho2``, ...) are scalars. Stacking
``c`` such controllers, each built for its own gains, replaces every number that differs between them by an
array holding each controller's value repeated ``width`` times (its slice of the batch), recursively through
the objects the controller holds (its law, its gains, a dataclass copy of them). The numbers the step reads
are then per-run: one vectorised step computes every candidate on its own runs, exactly what each would
compute alone (checked for every registered law by ``tests/test_ident_tune.py``). A law that keeps a
per-gain value somewhere this cannot see (a closure, a dict) would break that test, not silently mix
candidates.
"""

from __future__ import annotations

import copy
import dataclasses
import numbers
from typing import Any

import numpy as np

from hild.model.controllers.base import Controller


def _merge(values: list[Any], width: int) -> Any:
    first = values[0]
    if all(v is first for v in values):
        return first
    if all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in values):
        if all(v == first for v in values):
            return first
        return np.repeat(np.array(values, dtype=float), width)
    if isinstance(first, tuple) and all(isinstance(v, tuple) and len(v) == len(first) for v in values):
        return tuple(_merge([v[i] for v in values], width) for i in range(len(first)))
    if dataclasses.is_dataclass(first) and all(type(v) is type(first) for v in values):
        merged = {f.name: _merge([getattr(v, f.name) for v in values], width) for f in dataclasses.fields(first)}
        return dataclasses.replace(first, **merged)  # type: ignore[type-var]
    if hasattr(first, "__dict__") and all(type(v) is type(first) for v in values):
        out = copy.copy(first)
        for name in vars(first):
            object.__setattr__(out, name, _merge([vars(v)[name] for v in values], width))
        return out
    if isinstance(first, np.ndarray) or first is None or isinstance(first, str):
        return first  # design matrices kept for inspection, not read by the step
    raise TypeError(f"cannot stack {type(first).__name__} values {values!r}")


def stack(controllers: list[Controller], width: int) -> Controller:
    """One controller running ``controllers[i]`` on entries ``i*width .. (i+1)*width - 1`` of a batch."""
    if not controllers:
        raise ValueError("stack: no controllers")
    if len(controllers) == 1:
        return controllers[0]
    if len({type(c) for c in controllers}) != 1:
        raise ValueError("stack: controllers of different laws")
    out: Controller = _merge(list(controllers), width)
    return out
