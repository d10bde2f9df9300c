"""Arithmetic back-ends so one implementation of a control law or of the plant serves two uses.

The 1 kHz loop runs the laws on plain Python floats (numpy is ~10x slower for scalars); the Monte Carlo runs the
very same code across hundreds of plants at once on numpy arrays. Code written against :data:`FLOAT` or
:data:`ARRAY` uses only the operators ``+ - * /`` and the functions below, never ``if`` on a value.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

#: What a control law, the plant and the specimen compute on: a float (one scenario, the 1 kHz loop) or an array
#: of float64 (many scenarios at once, the Monte Carlo), with the same code.
Scalar = float | npt.NDArray[np.float64]


def _where(cond: Any, a: Any, b: Any) -> Any:
    return a if cond else b


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


class Ops:
    """A namespace of elementwise functions; attributes are plain functions, bound once by the user."""

    sqrt: Callable[..., Any]
    exp: Callable[..., Any]
    sin: Callable[..., Any]
    cos: Callable[..., Any]
    abs: Callable[..., Any]
    maximum: Callable[..., Any]
    minimum: Callable[..., Any]
    where: Callable[..., Any]
    clip: Callable[..., Any]
    isfinite: Callable[..., Any]

    def __init__(self, name: str, **funcs: Callable[..., Any]) -> None:
        self.name = name
        for key, fn in funcs.items():
            setattr(self, key, fn)

    def __repr__(self) -> str:
        return f"Ops({self.name})"


FLOAT = Ops(
    "float",
    sqrt=math.sqrt,
    exp=math.exp,
    sin=math.sin,
    cos=math.cos,
    abs=abs,
    maximum=max,
    minimum=min,
    where=_where,
    clip=_clip,
    isfinite=math.isfinite,
)

ARRAY = Ops(
    "array",
    sqrt=np.sqrt,
    exp=np.exp,
    sin=np.sin,
    cos=np.cos,
    abs=np.abs,
    maximum=np.maximum,
    minimum=np.minimum,
    where=np.where,
    clip=np.clip,
    isfinite=np.isfinite,
)
