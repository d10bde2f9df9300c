"""Where the shipped configuration lives, and how names like ``realistic`` resolve to files."""

from __future__ import annotations

import os
from pathlib import Path

from hild.errors import ConfigError

#: Environment override for the folder of shipped configs (documented in the README).
CONFIG_DIR_ENV = "HILD_CONFIG_DIR"


def config_dir() -> Path:
    """The folder holding the shipped configs: ``$HILD_CONFIG_DIR`` if set, else the installed ``hild.configs``."""
    env = os.environ.get(CONFIG_DIR_ENV)
    if env:
        return Path(env)
    try:
        import hild.configs
    except ModuleNotFoundError:  # running from a source checkout that is not installed
        import hild

        return Path(hild.__file__).resolve().parent.parent / "configs"
    return Path(hild.configs.__file__).resolve().parent


def runtime_dir() -> Path:
    """Where a daemon's control socket lives: ``/run/hild`` (the unit's RuntimeDirectory) when this user can
    write it, else ``$XDG_RUNTIME_DIR/hild``, else ``/tmp/hild-<uid>`` (made 0700), so that ``hild sim --ctl``
    and ``hild ctl`` of one user find each other without root."""
    run = Path("/run/hild")
    if run.is_dir() and os.access(run, os.W_OK | os.X_OK):
        return run
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(xdg) / "hild" if xdg and Path(xdg).is_dir() else Path(f"/tmp/hild-{os.getuid()}")
    base.mkdir(mode=0o700, exist_ok=True)
    if base.is_symlink() or base.stat().st_uid != os.getuid():
        raise ConfigError(f"runtime directory {str(base)!r} is not this user's own directory")
    return base


def shipped_dbc() -> Path:
    """The shipped DBC: ``hild.dbc`` in the configuration folder (:func:`config_dir`)."""
    return config_dir() / "hild.dbc"


def is_path(name_or_path: str, suffix: str = ".toml") -> bool:
    """Whether :func:`resolve` reads ``name_or_path`` as a path (it has the ``suffix`` or a ``/``), not as the name
    of a shipped file."""
    return Path(name_or_path).suffix == suffix or os.sep in name_or_path


def beside(path: str, folder: Path) -> str:
    """``path`` read from a file in ``folder``: a relative path joined to ``folder``, an absolute or empty one
    unchanged (so a config means the same file whatever the working directory of the process reading it)."""
    if not path or Path(path).is_absolute():
        return path
    return str(folder / path)


def resolve(name_or_path: str, kind: str, suffix: str = ".toml", what: str = "") -> Path:
    """Resolve ``name_or_path``: an existing file path, or the name of a shipped file under ``configs/<kind>``.

    ``kind`` is a subfolder such as ``"scenarios"`` or ``"gains"`` (empty for the top folder); ``what`` names the
    thing in messages (default: ``kind`` without its plural s).
    """
    what = what or (kind.rstrip("s") if kind else "config")
    p = Path(name_or_path)
    if is_path(name_or_path, suffix):
        if not p.exists():
            raise ConfigError(f"{what} file {name_or_path!r} does not exist")
        return p  # a directory, a FIFO or a device is named by the bounded reader that opens it
    folder = config_dir() / kind if kind else config_dir()
    candidate = folder / f"{name_or_path}{suffix}"
    if candidate.is_file():
        return candidate
    shipped = sorted(f.stem for f in folder.glob(f"*{suffix}"))
    raise ConfigError(
        f"no {what} named {name_or_path!r}: shipped ones are {', '.join(shipped) or 'none'}; "
        f"or give a path to a {suffix} file"
    )
