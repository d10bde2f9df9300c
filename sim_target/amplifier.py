"""The emulated servo valve amplifier: command frames in, spool drive out, with its own latching watchdog.

State machine (``AMP_State`` of VALVE_STATUS), on valid VALVE_COMMAND frames (DLC, CRC, alive counter and
range checked by an :class:`~drivers.e2e.E2EReceiver`):

=====================  ===============================  =================================================
state                  valid frame                      result
=====================  ===============================  =================================================
DISABLED / ENABLED     Enable = 1                       ENABLED, the command drives the spool
DISABLED / ENABLED     Enable = 0 (any Rearm)           DISABLED, spool to null (0 V)
WATCHDOG_LATCHED       Enable = 0, Rearm = 1            DISABLED (the latch clears; a later frame may enable)
WATCHDOG_LATCHED       anything else                    stays latched, spool at null
ENABLED                none for ``watchdog`` s          WATCHDOG_LATCHED, spool to null
=====================  ===============================  =================================================

Rearm with Enable = 1 is not a re-arm (the protocol honours it only with Enable = 0). The amplifier powers up
WATCHDOG_LATCHED by default, as a real one does until the controller re-arms it: a controller must send a
re-arm frame (Enable = 0, Rearm = 1) before it can enable. ``start_latched=False`` starts DISABLED instead.
The FAULT state of the protocol is never entered by the emulation. Bad frames are counted in ``rx_errors``
(saturating at 255, as AMP_RxErrors) and otherwise ignored; the watchdog runs on valid frames only.
"""

from __future__ import annotations

from drivers.codec import FrameStatus, MessageCodec
from drivers.e2e import E2EReceiver
from drivers.states import AmpState

_OK = FrameStatus.OK
RX_ERRORS_MAX = 255


_DISABLED = int(AmpState.DISABLED)
_ENABLED = int(AmpState.ENABLED)
_LATCHED = int(AmpState.WATCHDOG_LATCHED)


class ValveAmplifier:
    """Amplifier logic on the emulator's time (ns).

    Parameters
    ----------
    codec : MessageCodec
        VALVE_COMMAND (signals VALVE_Command, VALVE_Enable, VALVE_Rearm).
    watchdog_s : float
        Command timeout while enabled [s].
    u_max : float
        Output limit [V]; larger commands are clamped to +-u_max.
    start_latched : bool
        Power up WATCHDOG_LATCHED (default) or DISABLED.
    max_lost : int, optional
        E2E counter tolerance; default the DBC's ``E2EMaxLostFrames``.

    Attributes
    ----------
    state : int
        An :class:`AmpState` value.
    output : float
        What the spool driver gets [V]: the command while ENABLED, else 0.
    rx_errors : int
        Bad command frames, saturating at 255 (AMP_RxErrors).
    valid, bad, trips, rearms : int
        Valid command frames, bad ones (not saturating), watchdog trips, re-arms that cleared the latch.
    last_valid_ns, trip_ns : int
        Time of the last valid frame, and of the last watchdog trip (-1 before one).
    receiver : E2EReceiver
        The frame checks and their tallies by kind.
    """

    __slots__ = (
        "_n",
        "_receive",
        "_values",
        "_watchdog_ns",
        "bad",
        "last_valid_ns",
        "output",
        "rearms",
        "receiver",
        "rx_errors",
        "state",
        "trip_ns",
        "trips",
        "u_max",
        "valid",
    )

    def __init__(
        self,
        codec: MessageCodec,
        watchdog_s: float,
        u_max: float,
        start_latched: bool = True,
        max_lost: int | None = None,
    ) -> None:
        self.receiver = E2EReceiver(codec, max_lost)
        self._receive = self.receiver.receive
        self._values = self.receiver.values
        self._watchdog_ns = round(watchdog_s * 1e9)
        self.u_max = float(u_max)
        self.state = _LATCHED if start_latched else _DISABLED
        self.output = 0.0
        self.rx_errors = self.valid = self.bad = self.trips = self.rearms = 0
        self.last_valid_ns = 0
        self.trip_ns = -1

    @property
    def watchdog_ns(self) -> int:
        return self._watchdog_ns

    def receive(self, data: bytes | bytearray, t_ns: int) -> FrameStatus:
        """Check one VALVE_COMMAND payload that took effect at ``t_ns`` and apply it if valid."""
        status = self._receive(data)
        if status is not _OK:
            self.bad += 1
            if self.rx_errors < RX_ERRORS_MAX:
                self.rx_errors += 1
            return status
        v = self._values
        self.valid += 1
        self.last_valid_ns = t_ns
        state = self.state
        if v[1]:  # Enable
            if state != _LATCHED:
                u = v[0]
                lim = self.u_max
                self.output = lim if u > lim else (-lim if u < -lim else u)
                self.state = _ENABLED
            return status
        self.output = 0.0
        if state != _LATCHED:
            self.state = _DISABLED
        elif v[2]:  # Rearm with Enable = 0 clears the latch
            self.state = _DISABLED
            self.rearms += 1
        return status

    def tick(self, t_ns: int) -> float:
        """Run the watchdog at ``t_ns``; return the spool drive [V] for the time from ``t_ns`` on."""
        if self.state == _ENABLED and t_ns - self.last_valid_ns >= self._watchdog_ns:
            self.state = _LATCHED
            self.output = 0.0
            self.trips += 1
            self.trip_ns = t_ns
        return self.output
