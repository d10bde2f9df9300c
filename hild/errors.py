"""The error tree of the ``hild`` package.

Every error names what was wrong: the file, the key or signal, the value and the limit it broke.
Errors raised while handling another exception chain it with ``from err``.
"""

from __future__ import annotations


class HildError(Exception):
    """Base of every error raised by ``hild``."""


class ConfigError(HildError, ValueError):
    """A configuration, scenario or gains file (or a CLI argument) is wrong.

    Nothing has been applied when this is raised: loading is all-or-nothing.
    """


class ScenarioError(ConfigError):
    """A scenario file is wrong (a key, a type, a range or a trajectory)."""


class GainsError(ConfigError):
    """A gains file is wrong."""


class ControlError(HildError, ArithmeticError):
    """A control law or the plant model was given something it cannot work with."""


class SimulationError(HildError, RuntimeError):
    """An offline simulation could not run to its end."""


class RecordingError(ConfigError):
    """A recording given to identification is unusable: what is missing or wrong is named (bad input: exit 2)."""


class ExcitationError(HildError, ValueError):
    """An excitation profile would leave the supervisor's limits (position, velocity, pressure or command) on
    the nominal model; nothing has moved when this is raised."""


class MissingExtraError(HildError, ImportError):
    """An optional dependency is not installed: the message names the extra of hild that installs it."""


class ProgramError(ConfigError):
    """A test program (its TOML file or a drive file it names) is wrong: the segment, the key, the value and
    the bound are named."""


class ProgramLimitError(ExcitationError, ConfigError):
    """A test program would leave the supervisor's envelope or the plant's capability on the nominal model;
    it is refused before it is armed, naming the segment and the limit. Bad input, as a format error is (a
    ``ConfigError`` too: ``hild sim --program`` exits 2)."""


class CompensationError(ConfigError):
    """A peak/valley detector or compensator was configured with something it cannot work with (a non-finite
    target, an amplitude <= 0, inverted bounds, a gain out of range, a wrong type): the key, the value and the
    limit are named, and nothing is built."""


class OutputError(HildError):
    """An output (a report, a recording, a model file) could not be written after the work was done: a full disk,
    a failing device. The work itself has ended as it would have (a daemon run with the valve null); the message
    names the option, the path and the system's reason."""


class RunRecordError(ConfigError):
    """A recorded run given to ``hild report`` is unusable: a file missing, truncated, replaced or outside the
    run's directory, a key of the wrong type or range, a value that no run records. Bad input: exit 2."""
