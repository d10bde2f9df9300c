"""Configuration of :class:`~drivers.can_driver.CanDriver`: which python-can interface, and the read bounds.

It is also the ``[can]`` section of a daemon config (the daemon's config model composes this one), so each key
is declared here once: type, bound, default, unit and meaning. Every value is checked when the config is made;
a wrong one raises :class:`~drivers.errors.DriverConfigError` listing every problem, each naming the key, the
value and the limit, before anything opens. The bounds: ``rx_queue_size`` at most 1,000,000 frames (16 MB of
queued messages, minutes of the rig's traffic), ``max_frames_per_read`` at most 10,000 (a flood stalls one read
for ~10 ms at most), ``max_lost_frames`` 0..14 (the E2E alive counter counts 0..14).

The keys (generated from the model, :func:`hild.configcore.field_table`)::

{table}
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError, field_validator

from drivers.errors import DriverConfigError
from hild.configcore import Section, field_table, problems, unit

#: Bitrates of classical CAN controllers [bit/s].
STANDARD_BITRATES = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)
#: Keys of ``can.Bus`` that have keys of their own here (or are the driver's business).
RESERVED_BUS_OPTIONS = ("interface", "channel", "bitrate", "ignore_config", "can_filters", "rx_queue_size")


class CanConfig(Section):
    """How to reach the bus (see the module docstring for each key)."""

    interface: str = Field(
        "virtual",
        min_length=1,
        description="python-can interface: 'socketcan' on a rig, 'virtual' in-process (the default: nothing "
        "reaches a real bus unless a config names it)",
    )
    channel: str = Field("hild", min_length=1, description="channel: 'can0', 'vcan0', or a virtual bus name")
    bitrate: int = Field(
        1_000_000,
        ge=10_000,
        le=1_000_000,
        description="nominal bitrate, a classical CAN one (10 kbit/s .. 1 Mbit/s): passed to python-can "
        "(SocketCAN takes it from `ip link`) and the reference of the reported bus load",
        json_schema_extra=unit("bit/s"),
    )
    dbc: Path | None = Field(
        None,
        strict=False,
        description="the DBC to use; absent or empty: the shipped one",
        json_schema_extra=unit("path"),
    )
    bus_options: dict[str, Any] = Field(
        default_factory=dict, description="extra keyword arguments for can.Bus (interface specific)"
    )
    rx_queue_size: int = Field(
        4096,
        ge=16,
        le=1_000_000,
        description="receive queue bound of a 'virtual' bus (python-can's is unbounded); when full the sender "
        "gets an error; ignored by other interfaces (SocketCAN: SO_RCVBUF)",
        json_schema_extra=unit("frames"),
    )
    max_frames_per_read: int = Field(
        256, ge=4, le=10_000, description="at most this many frames per read, so that a flood cannot stall the loop"
    )
    max_lost_frames: int | None = Field(
        None,
        ge=0,
        le=14,
        description="E2E: lost frames in a row still OK; absent: the DBC's E2EMaxLostFrames",
        json_schema_extra=unit("frames"),
    )

    @classmethod
    def refused(cls, err: ValidationError) -> Exception:
        return DriverConfigError("CAN config: " + "; ".join(problems(err, CanConfig)))

    @field_validator("bitrate")
    @classmethod
    def _standard_bitrate(cls, value: int) -> int:
        if value not in STANDARD_BITRATES:
            raise ValueError(f"must be one of {', '.join(map(str, STANDARD_BITRATES))} bit/s")
        return value

    @field_validator("dbc", mode="before")
    @classmethod
    def _empty_is_shipped(cls, value: Any) -> Any:
        return None if value == "" else value

    @field_validator("bus_options")
    @classmethod
    def _no_reserved_options(cls, value: dict[str, Any]) -> dict[str, Any]:
        clash = sorted(set(RESERVED_BUS_OPTIONS) & set(value))
        if clash:
            raise ValueError(f"must not set {', '.join(clash)} (they have their own keys)")
        return value

    @classmethod
    def from_mapping(cls, table: object) -> CanConfig:
        """Build from a TOML-like table; unknown keys are refused, not ignored."""
        if not isinstance(table, dict):
            raise DriverConfigError(f"CAN config must be a table, got {type(table).__name__}")
        try:
            return cls.model_validate(table)
        except ValidationError as err:
            raise cls.refused(err) from err


__doc__ = (__doc__ or "").format(table="\n".join("    " + line for line in field_table(CanConfig).splitlines()))
