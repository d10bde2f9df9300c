"""The optional dependencies (extras) of hild, and a clear error when one is missing.

The core install runs the daemon (``hild run``, ``check-config``, ``sim``, ``simulate``, ``hild-sim``); the
viewer's Rerun and commissioning's matplotlib and pyarrow are extras (``pip install 'hild[view]'``,
``'hild[commission]'``, ``'hild[all]'``). Whatever needs one calls :func:`require` before it starts any work, so a
missing extra is refused up front, naming what to install, never as a traceback halfway through.
"""

from __future__ import annotations

import importlib.util

from hild.errors import MissingExtraError

#: importable module -> the distribution that provides it
DISTRIBUTIONS = {"rerun": "rerun-sdk", "pyarrow": "pyarrow", "matplotlib": "matplotlib"}

#: extra -> the modules it provides (pyproject.toml's [project.optional-dependencies])
EXTRAS: dict[str, tuple[str, ...]] = {
    "view": ("rerun", "pyarrow"),
    "commission": ("matplotlib", "pyarrow", "rerun"),
}


def installed(module: str) -> bool:
    """Whether ``module`` can be imported (found on the path; not imported)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def missing(extra: str) -> list[str]:
    """The distributions of ``extra`` that are not installed."""
    return [DISTRIBUTIONS[m] for m in EXTRAS[extra] if not installed(m)]


def install_hint(extra: str) -> str:
    return f"install the '{extra}' extra: pip install 'hild[{extra}]' (or 'hild[all]')"


def require(what: str, extra: str, modules: tuple[str, ...] | None = None) -> None:
    """Raise :class:`MissingExtraError` if ``modules`` (default: all of ``extra``'s) are not installed."""
    absent = [DISTRIBUTIONS[m] for m in (EXTRAS[extra] if modules is None else modules) if not installed(m)]
    if absent:
        raise MissingExtraError(f"{what} needs {', '.join(absent)} (not installed): {install_hint(extra)}")
