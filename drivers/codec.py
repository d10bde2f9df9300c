"""The CAN codec of hild: one :class:`MessageCodec` per DBC message, with a fast path built from the DBC's numbers.

cantools loads and checks the DBC and stays the reference; the hot path never calls it. At load time
each message's layout (:mod:`drivers.layout`) is checked and its numbers are bound into two closures
(:mod:`drivers.fastpath`); nothing read from the file is ever compiled or executed, and its text (names,
units, comments) is data only. The tests hold the fast path to cantools on every message.

Hot-path use, three frames a cycle::

    proto = Protocol.load(path)
    cmd = proto["VALVE_COMMAND"]
    frame = cmd.pack(counter, command_v, enable, rearm)      # bytes; EncodeError if a value is out of range
    pos = proto["SENSOR_POSITION"]
    buf = pos.new_buffer()
    status = pos.decode_into(data, buf)                      # FrameStatus; never raises for a bad frame

``pack`` and ``decode_into`` are plain functions stored on the codec (no bound-method call). For counter
checking across frames, see :class:`drivers.e2e.E2EReceiver`.
"""

from __future__ import annotations

import hashlib
import io
import math
from collections.abc import Callable, Iterator, Mapping
from enum import IntEnum
from pathlib import Path
from typing import Any

import cantools

from drivers import fastpath
from drivers.errors import EncodeError, ProtocolError
from drivers.layout import COUNTER_BITS, MessageLayout, message_layout
from hild.configcore import read_bounded
from hild.configcore import InputFileError

#: File name of the shipped DBC in the configuration folder.
DBC_NAME = "hild.dbc"
#: Largest DBC read [bytes]: the shipped one is ~6 KB; cantools takes ~230x a file's size in memory (5 MB: 1.2 GB).
MAX_DBC_BYTES = 1 << 20


class FrameStatus(IntEnum):
    """What was wrong with a received frame (``OK`` if nothing)."""

    OK = 0
    WRONG_DLC = 1
    BAD_CRC = 2
    OUT_OF_RANGE = 3
    REPEATED_COUNTER = 4  #: same alive counter as the previous frame: the sender is frozen
    COUNTER_JUMP = 5  #: more frames lost than the message's E2EMaxLostFrames
    UNKNOWN_ID = 6  #: no message of the protocol has this identifier


Values = tuple[float | int, ...]


class MessageCodec:
    """Encoder and decoder of one message.

    Attributes
    ----------
    name, frame_id, dlc : str, int, int
        As in the DBC.
    cycle_time_ms : int
        ``GenMsgCycleTime`` of the message [ms].
    max_lost_frames : int
        ``E2EMaxLostFrames``: lost frames in a row a receiver tolerates.
    signal_names, units : tuple[str, ...]
        The payload signals in start-bit order (the order of ``pack`` arguments and of decoded values),
        without the counter and CRC; and their units.
    layout : MessageLayout
        What the fast path was built from.
    fast_path : drivers.fastpath.FastPath
        The numbers the fast path closes over (for inspection).
    pack : Callable[..., bytes]
        ``pack(counter, v0, v1, ...)`` with physical values in ``signal_names`` order; raises
        :class:`EncodeError` for a value outside its range (or NaN/inf) and for a counter outside 0..15.
    decode_into : Callable[[bytes | bytearray, list], FrameStatus]
        ``decode_into(data, out)``: ``WRONG_DLC`` / ``BAD_CRC`` leave ``out`` untouched; otherwise the alive
        counter goes to ``out[n]``, and with ``OK`` the values go to ``out[0..n-1]`` (``OUT_OF_RANGE`` leaves
        them untouched). ``out`` needs ``n + 1`` slots: :meth:`new_buffer`.
    """

    __slots__ = (
        "cycle_time_ms",
        "decode_into",
        "dlc",
        "fast_path",
        "frame_id",
        "layout",
        "max_lost_frames",
        "name",
        "pack",
        "signal_names",
        "units",
    )

    def __init__(self, layout: MessageLayout) -> None:
        self.layout = layout
        self.name = layout.name
        self.frame_id = layout.frame_id
        self.dlc = layout.dlc
        self.cycle_time_ms = layout.cycle_time_ms
        self.max_lost_frames = layout.max_lost_frames
        self.signal_names = tuple(s.name for s in layout.signals)
        self.units = tuple(s.unit for s in layout.signals)
        self.fast_path = fastpath.fast_path(layout)
        statuses = (FrameStatus.OK, FrameStatus.WRONG_DLC, FrameStatus.BAD_CRC, FrameStatus.OUT_OF_RANGE)
        pack, decode_into = fastpath.build(self.fast_path, statuses, *self._error_factories(layout))
        self.pack: Callable[..., bytes] = pack
        self.decode_into: Callable[[bytes | bytearray, list[Any]], FrameStatus] = decode_into

    @staticmethod
    def _error_factories(
        layout: MessageLayout,
    ) -> tuple[Callable[[int, Any], EncodeError], Callable[[object], EncodeError]]:

        def range_error(index: int, value: Any) -> EncodeError:
            sig = layout.signals[index]
            where = f"message {layout.name!r}, signal {sig.name!r}: value {value!r}"
            if not math.isfinite(value):
                problem = f"is not finite (range [{sig.minimum:g}, {sig.maximum:g}] {sig.unit})"
            elif value < sig.minimum:
                problem = f"is below the minimum {sig.minimum:g} {sig.unit}"
            else:
                problem = f"is above the maximum {sig.maximum:g} {sig.unit}"
            return EncodeError(f"{where} {problem}")

        def counter_error(value: object) -> EncodeError:
            return EncodeError(
                f"message {layout.name!r}, signal {layout.counter_name!r}: alive counter {value!r} "
                f"is not an integer in [0, {(1 << COUNTER_BITS) - 1}]"
            )

        return range_error, counter_error

    def new_buffer(self) -> list[Any]:
        """A list with room for the decoded values and the counter (``n + 1`` slots, NaN / -1)."""
        return [math.nan] * len(self.signal_names) + [-1]

    def unpack(self, data: bytes | bytearray) -> tuple[FrameStatus, int, Values]:
        """Decode one frame without state: ``(status, counter, values)``.

        ``counter`` is -1 and ``values`` empty when the frame could not be read (wrong DLC, bad CRC);
        ``values`` is empty when it is out of range. Allocates; for tools and tests, not the hot path.
        """
        buf = self.new_buffer()
        status = self.decode_into(data, buf)
        values = tuple(buf[:-1]) if status is FrameStatus.OK else ()
        return status, buf[-1], values

    def __repr__(self) -> str:
        return f"MessageCodec({self.name}, id={self.frame_id:#x}, dlc={self.dlc}, {self.signal_names})"


def _syntax_error(err: BaseException) -> str | None:
    """``"syntax error at line L, column C"`` if ``err`` comes from the DBC parser, else None."""
    cause: BaseException | None = err
    while cause is not None:
        line, column = getattr(cause, "line", None), getattr(cause, "column", None)
        if isinstance(line, int) and isinstance(column, int):
            return f"syntax error at line {line}, column {column}"
        cause = cause.__cause__ or cause.__context__
    return None


def _printable(text: str, limit: int = 200) -> str:
    """``text`` with control characters escaped, cut to ``limit`` characters."""
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return text if len(text) <= limit else text[:limit] + "..."


#: Protocols loaded, by file identity (:meth:`Protocol.load`); the oldest goes beyond :data:`_LOADED_MAX`.
_LOADED: dict[tuple[str, bytes], Protocol] = {}
_LOADED_MAX = 8
_CACHED_MAX_BYTES = 1 << 20


class Protocol(Mapping[str, MessageCodec]):
    """All messages of a DBC, by name (``proto["VALVE_COMMAND"]``) and by frame ID (:meth:`by_id`).

    Parameters
    ----------
    database : cantools.database.can.Database
        The loaded DBC; kept as :attr:`database`, the reference the fast path is tested against.
    """

    def __init__(self, database: cantools.database.can.Database) -> None:
        self.database = database
        self._by_name: dict[str, MessageCodec] = {}
        self._by_id: dict[int, MessageCodec] = {}
        for message in database.messages:
            codec = MessageCodec(message_layout(message, database))
            if codec.frame_id in self._by_id:
                raise ProtocolError(
                    f"message {codec.name!r}: ID {codec.frame_id:#x} is already used by "
                    f"{self._by_id[codec.frame_id].name!r}"
                )
            self._by_name[codec.name] = codec
            self._by_id[codec.frame_id] = codec

    @classmethod
    def load(cls, path: str | Path) -> Protocol:
        """Load and check a DBC (read within :data:`MAX_DBC_BYTES`); :class:`ProtocolError` if unusable. A file
        loaded before with the same content (its path and sha256) gives the same :class:`Protocol` again, not a
        second parse: the driver, the emulator and the checks of one run share one (a protocol is never changed
        once made)."""
        dbc = Path(path)
        try:
            data = read_bounded(dbc, max_bytes=MAX_DBC_BYTES, what="DBC")
        except InputFileError as err:
            raise ProtocolError(f"DBC {str(dbc)!r} cannot be loaded: {str(err).removeprefix(f'{dbc}: ')}") from err
        key = (str(dbc.resolve()), hashlib.sha256(data).digest())
        if cls is Protocol and key in _LOADED:
            return _LOADED[key]
        # as cantools' load_file reads it (cp1252, undecodable bytes replaced, universal newlines), from the bytes
        # read within the bound: a FIFO, a device or a file that grows never reaches the parser
        text = io.TextIOWrapper(io.BytesIO(data), encoding="cp1252", errors="replace").read()
        try:
            database: Any = cantools.database.load_string(text, database_format="dbc", strict=True)
        except (OSError, cantools.database.Error, ValueError, ArithmeticError) as err:
            syntax = _syntax_error(err)
            if syntax is not None:
                # The parser's message and its exception quote the offending line of the file: neither is
                # passed on (``from None``), only where it is.
                raise ProtocolError(f"DBC {str(dbc)!r} cannot be loaded: {syntax}") from None
            raise ProtocolError(f"DBC {str(dbc)!r} cannot be loaded: {_printable(str(err))}") from err
        if not database.messages:
            raise ProtocolError(f"DBC {str(dbc)!r} has no messages")
        try:
            protocol = cls(database)
        except ProtocolError as err:
            raise ProtocolError(f"DBC {str(dbc)!r}: {err}") from err
        if cls is Protocol:
            if len(_LOADED) >= _LOADED_MAX:
                del _LOADED[next(iter(_LOADED))]
            _LOADED[key] = protocol
        return protocol

    def __getitem__(self, name: str) -> MessageCodec:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"no message {name!r} in the DBC; it has {', '.join(self._by_name)}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._by_name)

    def __len__(self) -> int:
        return len(self._by_name)

    def require(self, name: str, signals: tuple[str, ...], user: str) -> MessageCodec:
        """The codec of message ``name``, checked to carry exactly ``signals`` in that order (what ``user``, e.g.
        "the CAN driver", maps by position); :class:`ProtocolError` naming what differs otherwise."""
        codec = self._by_name.get(name)
        if codec is None:
            raise ProtocolError(f"the DBC has no message {name!r}, which {user} needs")
        if codec.signal_names != signals:
            raise ProtocolError(f"message {name!r} has signals {codec.signal_names}; {user} maps {signals}")
        return codec

    def by_id(self, frame_id: int) -> MessageCodec | None:
        """The codec of ``frame_id``, or None if the protocol has no such message."""
        return self._by_id.get(frame_id)

    def unpack(self, frame_id: int, data: bytes | bytearray) -> tuple[FrameStatus, int, Values]:
        """Stateless decode of any frame: as :meth:`MessageCodec.unpack`, ``UNKNOWN_ID`` for a foreign ID."""
        codec = self._by_id.get(frame_id)
        if codec is None:
            return FrameStatus.UNKNOWN_ID, -1, ()
        return codec.unpack(data)
