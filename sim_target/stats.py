"""What an emulator run did: its counters, and the summary ``hild-sim`` prints and tests read."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from sim_target.amplifier import AmpState

if TYPE_CHECKING:
    from sim_target.emulator import Emulator


class EmulatorStats:
    """Counters of an emulator run (the per-message ones are on its transmitters, the sending ones on its
    outbox).

    Attributes
    ----------
    steps, rx_frames, ignored : int
        Calls of ``step``; frames drained; frames drained that were not a command for the rig.
    rx_truncated, rx_errors : int
        Drains stopped at ``max_frames_per_step``; receive calls that raised.
    commands_in_bus_off : int
        Command frames discarded because they came while a bus_off fault was active.
    gaps, skipped_ns : int
        Gaps longer than ``max_gap``, and the time held over them without integrating [ns].
    clock_backwards : int
        Calls with a ``now_ns`` earlier than the previous one (ignored).
    """

    __slots__ = (
        "clock_backwards",
        "commands_in_bus_off",
        "gaps",
        "ignored",
        "rx_errors",
        "rx_frames",
        "rx_truncated",
        "skipped_ns",
        "steps",
    )

    def __init__(self) -> None:
        self.steps = self.rx_frames = self.ignored = self.rx_truncated = self.rx_errors = 0
        self.commands_in_bus_off = self.gaps = self.skipped_ns = self.clock_backwards = 0

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.__slots__}


def summarize(emulator: Emulator) -> dict[str, object]:
    """The counts of ``emulator`` so far as plain data (allocates; for the end of a run, not the loop)."""
    amp = emulator.amplifier
    rx = amp.receiver
    outbox = emulator.outbox
    stats = emulator.stats.as_dict()
    stats.update(
        error_frames_sent=outbox.error_frames_sent,
        error_frames_failed=outbox.error_frames_failed,
        held_peak=outbox.held_peak,
    )
    out: dict[str, Any] = {
        "time_s": emulator.time_ns * 1e-9,
        "steps": emulator.stats.steps,
        "integration_steps": emulator.integration_steps,
        "frames": {tx.name: tx.counts() for tx in emulator.transmitters},
        "commands": {
            "valid": amp.valid,
            "bad": amp.bad,
            "bad_crc": rx.bad_crc,
            "wrong_dlc": rx.wrong_dlc,
            "repeated_counter": rx.repeated,
            "counter_jump": rx.jumps,
            "out_of_range": rx.out_of_range,
            "lost_frames": rx.lost,
        },
        "amplifier": {
            "state": AmpState(amp.state).name,
            "watchdog_trips": amp.trips,
            "rearms": amp.rearms,
            "rx_errors": amp.rx_errors,
        },
        "faults": emulator.faults.summary(),
        "stats": stats,
    }
    if emulator.power_unit is not None:
        out["power_unit"] = emulator.power_unit.counts()
    return out
