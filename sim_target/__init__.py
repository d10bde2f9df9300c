"""The hild plant emulator: a CAN node playing the servo-hydraulic rig (sensors and valve amplifier; with
``[emulator.hpu]`` and ``[emulator.rig_io]`` also the power unit and the rig I/O node).

Lock-step use, inside a control loop (each cycle, before the loop reads its driver)::

    emulator = Emulator(scenario, bus, protocol)
    emulator.step(now_ns)

Or :class:`EmulatorThread` (a thread of the caller's process), or ``hild-sim`` (a process of its own).
"""

from __future__ import annotations

from sim_target.amplifier import AmpState, ValveAmplifier
from sim_target.emulator import Emulator
from sim_target.errors import FaultSpecError, SimBusError, SimConfigError, SimError, SimOperationError
from sim_target.faults import check_fault, describe, parse_fault
from sim_target.plant_node import Truth
from sim_target.power_unit import PowerUnit
from sim_target.runner import EmulatorThread, make_ticker, run_paced
from sim_target.stats import EmulatorStats

__all__ = [
    "AmpState",
    "Emulator",
    "EmulatorStats",
    "EmulatorThread",
    "PowerUnit",
    "FaultSpecError",
    "SimBusError",
    "SimConfigError",
    "SimError",
    "SimOperationError",
    "Truth",
    "ValveAmplifier",
    "check_fault",
    "describe",
    "make_ticker",
    "parse_fault",
    "run_paced",
]
