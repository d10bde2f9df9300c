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


def shipped_dbc() -> Path:
    """The shipped DBC: ``hild.dbc`` in the configuration folder (:func:`config_dir`)."""
    return config_dir() / "hild.dbc"


def resolve(name_or_path: str, kind: str, suffix: str = ".toml", what: str = "") -> Path:
    """Resolve ``name_or_path``: an existing file path, or the name of a shipped file under ``configs/<kind>``.

    ``kind`` is a subfolder such as ``"scenarios"`` or ``"gains"`` (empty for the top folder); ``what`` names the
    thing in messages (default: ``kind`` without its plural s).
    """
    what = what or (kind.rstrip("s") if kind else "config")
    p = Path(name_or_path)
    if p.suffix == suffix or os.sep in name_or_path:
        if not p.is_file():
            raise ConfigError(f"{what} file {name_or_path!r} does not exist")
        return p
    folder = config_dir() / kind if kind else config_dir()
    candidate = folder / f"{name_or_path}{suffix}"
    if candidate.is_file():
        return candidate
    shipped = sorted(f.stem for f in folder.glob(f"*{suffix}"))
    raise ConfigError(
        f"no {what} named {name_or_path!r}: shipped ones are {', '.join(shipped) or 'none'}; "
        f"or give a path to a {suffix} file"
    )
