"""No ``Any`` at a boundary between packages: every public function and method of hild, drivers and sim_target
has annotations that evaluate (a misspelt or unimported name fails here, as it would in a type checker), and no
parameter or return of one is a bare ``typing.Any`` (or ``Any | None``) but for the few listed below.

Names a module imports only under ``if TYPE_CHECKING:`` (a library too heavy for ``hild --help`` to import) are
resolved by running those blocks here, so they are checked against the real library too.
"""

from __future__ import annotations

import ast
import functools
import importlib
import inspect
import operator
import pkgutil
import sys
import types
import typing
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("hild", "drivers", "sim_target")

#: ``module:qualname`` -> why ``Any`` is the honest type there. Short on purpose: each entry is a promise that no
#: precise type exists, not a to-do.
ALLOWED_ANY: dict[str, str] = {
    # A frozen, slotted dataclass generated at run time from the model's fields, for a hot path to read: it has
    # the model's attributes and no class a signature could name.
    "hild.configcore:Section.plain": "a dataclass made at run time from the model's fields",
}

#: The same for a ``dict``/``Mapping`` of ``str`` to ``Any`` (JSON-like data is ``object`` until checked).
ALLOWED_DICT_ANY: dict[str, str] = {
    # The emulator command's own run summary: it carries the ticker and the recorder objects, and its one reader
    # is in the same module (a structure of the CLI, not JSON).
    "hild.cli.emulator:format_summary": "holds live objects; read in its own module",
}


def _modules() -> Iterator[types.ModuleType]:
    for name in PACKAGES:
        package = importlib.import_module(name)
        yield package
        for info in pkgutil.walk_packages(package.__path__, prefix=f"{name}."):
            if info.name.rsplit(".", 1)[-1] == "__main__":
                continue  # runs the program on import; its body is a call of what the other modules define
            yield importlib.import_module(info.name)


@functools.cache
def _namespace(module: types.ModuleType) -> dict[str, object]:
    """The module's globals plus what its ``if TYPE_CHECKING:`` blocks import."""
    namespace = dict(vars(module))
    source = inspect.getsource(module)
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING"):
            block = ast.Module(body=node.body, type_ignores=[])
            exec(compile(block, module.__file__ or module.__name__, "exec"), namespace)  # noqa: S102
    return namespace


def _ours(cls: type) -> bool:
    return cls.__module__.split(".", 1)[0] in PACKAGES


def _public(name: str) -> bool:
    return not name.startswith("_") or (name.startswith("__") and name.endswith("__"))


def _functions(module: types.ModuleType) -> Iterator[tuple[str, Callable[..., object], type | None]]:
    """``qualname``, function and class of every public function, and of every public method of a public class,
    that the module itself defines (a re-export is checked where it is defined)."""

    def members(owner: type) -> Iterator[tuple[str, Callable[..., object], type | None]]:
        for name, raw in vars(owner).items():
            if not _public(name):
                continue
            if isinstance(raw, (staticmethod, classmethod)):
                raw = raw.__func__
            if isinstance(raw, property):
                for accessor in (raw.fget, raw.fset):
                    if accessor is not None:
                        yield f"{owner.__qualname__}.{name}", accessor, owner
            elif inspect.isfunction(raw) and raw.__module__ == module.__name__:
                yield raw.__qualname__, raw, owner
            elif inspect.isclass(raw) and raw.__module__ == module.__name__:
                yield from members(raw)

    for name, obj in vars(module).items():
        if name.startswith("_") or getattr(obj, "__module__", None) != module.__name__:
            continue
        if inspect.isfunction(obj):
            yield obj.__qualname__, obj, None
        elif inspect.isclass(obj):
            yield from members(obj)


def _bare_any(hint: object) -> bool:
    if hint is typing.Any:
        return True
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return set(typing.get_args(hint)) <= {typing.Any, type(None)} and typing.Any in typing.get_args(hint)
    return False


def _dict_of_any(hint: object) -> bool:
    """A ``dict``/``Mapping``/... of ``str`` to ``Any``, anywhere inside ``hint``."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) is not None and len(args) == 2 and args[0] is str and args[1] is typing.Any:
        return True
    return any(_dict_of_any(a) for a in args if not isinstance(a, list | type(Ellipsis)))


class Walk(typing.NamedTuple):
    signatures: list[tuple[str, dict[str, object]]]
    unevaluable: list[str]


def _walk() -> Walk:
    walk = Walk([], [])
    seen: set[int] = set()
    for module in _modules():
        for qualname, fn, owner in _functions(module):
            if id(fn) in seen:
                continue
            seen.add(id(fn))
            key = f"{module.__name__}:{qualname}"
            try:
                namespace = _namespace(module)
                if owner is not None:  # a dataclass's generated __init__ has the annotations of its bases' modules
                    bases = [_namespace(sys.modules[c.__module__]) for c in reversed(owner.__mro__) if _ours(c)]
                    namespace = functools.reduce(operator.or_, bases)
                walk.signatures.append((key, typing.get_type_hints(fn, globalns=namespace, include_extras=True)))
            except Exception as err:  # noqa: BLE001 - any failure to evaluate is the finding, named in the test
                walk.unevaluable.append(f"{key}: {type(err).__name__}: {err}")
    return walk


@pytest.fixture(scope="module")
def walk() -> Walk:
    sys.path.insert(0, str(ROOT))
    try:
        return _walk()
    finally:
        sys.path.remove(str(ROOT))


@pytest.fixture(scope="module")
def signatures(walk: Walk) -> list[tuple[str, dict[str, object]]]:
    return walk.signatures


def test_every_annotation_evaluates(walk: Walk) -> None:
    assert not walk.unevaluable, f"{len(walk.unevaluable)} public signatures that do not evaluate:\n" + "\n".join(
        walk.unevaluable
    )


def test_every_package_is_walked(signatures: list[tuple[str, dict[str, object]]]) -> None:
    walked = {key.split(".", 1)[0].split(":", 1)[0] for key, _ in signatures}
    assert walked == set(PACKAGES)
    # a walk that found a handful of functions would pass the next test without checking anything
    assert len(signatures) > 1000, len(signatures)


def test_no_public_signature_is_bare_any(signatures: list[tuple[str, dict[str, object]]]) -> None:
    found = sorted(
        f"{key}({', '.join(name for name, hint in hints.items() if _bare_any(hint))})"
        for key, hints in signatures
        if key not in ALLOWED_ANY and any(_bare_any(hint) for hint in hints.values())
    )
    assert not found, f"{len(found)} public signatures with a bare Any:\n" + "\n".join(found)


def test_no_public_signature_takes_or_gives_a_dict_of_any(signatures: list[tuple[str, dict[str, object]]]) -> None:
    found = sorted(
        key
        for key, hints in signatures
        if key not in ALLOWED_DICT_ANY and any(_dict_of_any(hint) for hint in hints.values())
    )
    assert not found, f"{len(found)} public signatures with a dict of str to Any:\n" + "\n".join(found)


def test_the_allow_lists_are_still_needed(signatures: list[tuple[str, dict[str, object]]]) -> None:
    anys = {key for key, hints in signatures if any(_bare_any(hint) for hint in hints.values())}
    dicts = {key for key, hints in signatures if any(_dict_of_any(hint) for hint in hints.values())}
    stale = sorted((set(ALLOWED_ANY) - anys) | (set(ALLOWED_DICT_ANY) - dicts))
    assert not stale, f"allowed an Any that is no longer there (drop it from its allow-list): {stale}"


def test_the_check_sees_a_bare_any() -> None:
    def probe(value: typing.Any, other: int) -> typing.Any | None:
        return value

    hints = typing.get_type_hints(probe)
    assert _bare_any(hints["value"]) and _bare_any(hints["return"]) and not _bare_any(hints["other"])
    assert not _bare_any(dict[str, typing.Any]) and not _bare_any(int | None)
    assert _dict_of_any(dict[str, typing.Any] | None) and _dict_of_any(tuple[typing.Mapping[str, typing.Any], ...])
    assert not _dict_of_any(dict[str, object]) and not _dict_of_any(typing.Callable[..., typing.Any])


def test_the_walk_resolves_type_checking_imports_and_fails_a_wrong_name(tmp_path: Path) -> None:
    source = (
        "from __future__ import annotations\n"
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from decimal import Decimal\n"
        "def good(x: Decimal) -> int: ...\n"
        "def bad(x: Decimall) -> int: ...\n"
    )
    (tmp_path / "boundary_probe.py").write_text(source)
    sys.path.insert(0, str(tmp_path))
    try:
        probe = importlib.import_module("boundary_probe")
        namespace = _namespace(probe)
        assert "Decimal" not in vars(probe)  # only the walk's namespace has it
        from decimal import Decimal

        assert typing.get_type_hints(probe.good, globalns=namespace)["x"] is Decimal
        with pytest.raises(NameError, match="Decimall"):
            typing.get_type_hints(probe.bad, globalns=namespace)
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("boundary_probe", None)
