"""Typed ping-protocol messages for the Ping360, and ``device_data`` → ``Ping`` (pure).

Every message is a frozen dataclass whose fields are the wire fields, named and ordered as in the
protocol definition (PROTOCOLS.md §1.2), in device units: ``angle`` in gradians (0..399),
``transmit_duration`` in µs, ``sample_period`` in 25 ns ticks, ``transmit_frequency`` in kHz. Each
class has ``MESSAGE_ID``, ``pack()`` (payload bytes), ``encode(src, dst)`` (whole frame) and
``unpack(payload)``; :func:`decode` turns a :class:`~sonar.protocol.Packet` into the right class.

Layouts come from brping
------------------------
Message ids, struct formats and field order are taken from ``brping.definitions``
(bluerobotics-ping) at import time, not retyped: each class's dataclass fields are checked against
brping's ``field_names`` and its struct is ``'<' + format`` (import fails loudly if they disagree).
Importing ``brping.definitions`` runs ``brping/__init__``, which imports ``serial`` and ``socket``;
nothing here uses them (this module still does no I/O).
Where we deviate from brping, and why:

- We read the per-family tables ``payload_dict_common`` and ``payload_dict_ping360`` rather than
  ``payload_dict_all``: the latter is built by ``dict.update`` and S500 entries overwrite nine
  Ping1D ids (docs/brping-notes.md). For the ids used here all three agree (a test checks it).
- Vector messages (``device_data``, ``auto_device_data``) carry ``data_length`` on the wire; here it
  is the property ``len(data)``, never a separate field, so it cannot disagree with the data. On
  decode a disagreement is a :class:`~sonar.errors.ProtocolError` (brping silently keeps the bytes).
- Empty ``data`` (the reply to ``transducer`` with ``transmit=0``) packs correctly; brping's
  ``pack_msg_data`` raises ``struct.error`` for it (PROTOCOLS.md §1.8).
- Text fields (``nack_message``, ``ascii_message``) are ``str`` decoded as Latin-1, which maps every
  byte to one character and back, so any payload round-trips; brping cannot even construct these
  two messages (its constructor raises TypeError).
- A fixed-size payload of the wrong length is a ProtocolError (brping prints and returns an object
  without the fields).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import ClassVar, Self, TypeVar, cast

import numpy as np
from brping import definitions as _brping

from sonar.errors import ProtocolError
from sonar.ping import Ping
from sonar.protocol import MAX_PAYLOAD_LENGTH, Packet, encode_packet

_DEFINITIONS: dict[int, dict[str, object]] = {
    **_brping.payload_dict_common,
    **_brping.payload_dict_ping360,
}
"""brping's definitions of the common and Ping360 messages, keyed by message id."""

_FORMAT_MAX = {"B": 0xFF, "H": 0xFFFF, "I": 0xFFFFFFFF}
"""Largest value of each unsigned struct code used by the Ping360 definitions."""


@dataclass(frozen=True)
class _Layout:
    """Wire layout of one message, derived from brping's definition."""

    name: str
    struct: struct.Struct
    fields: tuple[str, ...]  # static fields in wire order, without data_length
    limits: tuple[int, ...]  # largest value of each static field
    tail_kind: str  # "" (fixed size), "vector" (u16 data_length + u8[]) or "text" (char[])
    tail_field: str  # name of the variable-length last field ("" for a fixed-size message)

    @property
    def static_length(self) -> int:
        """Bytes before the variable part (the whole payload for a fixed-size message)."""
        return self.struct.size


class _Message:
    """Behaviour shared by every message class; the layout is attached by ``_message``."""

    MESSAGE_ID: ClassVar[int]
    _LAYOUT: ClassVar[_Layout]

    def __post_init__(self) -> None:
        layout = self._LAYOUT
        for name, limit in zip(layout.fields, layout.limits, strict=True):
            value = getattr(self, name)
            if not isinstance(value, int) or not 0 <= value <= limit:
                raise ProtocolError(
                    f"{layout.name}.{name} = {value!r} is not an integer in 0..{limit}"
                )
        room = MAX_PAYLOAD_LENGTH - layout.static_length
        where = f"{layout.name}.{layout.tail_field}"
        if layout.tail_kind == "vector":
            data = getattr(self, layout.tail_field)
            if not isinstance(data, bytes | bytearray | memoryview):
                raise ProtocolError(f"{where} must be bytes, got {type(data).__name__}")
            if len(data) > room:
                raise ProtocolError(f"{where} has {len(data)} bytes, at most {room} fit")
            # Freeze a bytearray/memoryview argument into bytes so the message stays immutable.
            object.__setattr__(self, layout.tail_field, bytes(data))
        elif layout.tail_kind == "text":
            text = getattr(self, layout.tail_field)
            if not isinstance(text, str):
                raise ProtocolError(f"{where} must be str, got {text!r}")
            try:
                size = len(text.encode("latin-1"))
            except UnicodeEncodeError as exc:
                raise ProtocolError(f"{where} {text!r} has a character outside Latin-1") from exc
            if size > room:
                raise ProtocolError(f"{where} has {size} bytes, at most {room} fit")

    def pack(self) -> bytes:
        """The payload bytes (no header, no checksum)."""
        layout = self._LAYOUT
        values = [getattr(self, name) for name in layout.fields]
        if layout.tail_kind == "vector":
            data: bytes = getattr(self, layout.tail_field)
            return layout.struct.pack(*values, len(data)) + data
        head = layout.struct.pack(*values)
        if layout.tail_kind == "text":
            return head + str(getattr(self, layout.tail_field)).encode("latin-1")
        return head

    def encode(self, src: int = 0, dst: int = 0) -> bytes:
        """The complete frame: header, payload, checksum."""
        return encode_packet(self.MESSAGE_ID, self.pack(), src, dst)

    @classmethod
    def unpack(cls, payload: bytes | bytearray | memoryview) -> Self:
        """Decode a payload of this message.

        Raises
        ------
        ProtocolError
            If the payload length does not fit the layout (fixed size, fixed part, or
            ``data_length``).
        """
        return cls(*cls._values(payload))

    @classmethod
    def _values(cls, payload: bytes | bytearray | memoryview) -> list[object]:
        """Constructor arguments from a payload, checking its length against the layout."""
        layout = cls._LAYOUT
        buf = bytes(payload)
        static = layout.static_length
        if not layout.tail_kind:
            if len(buf) != static:
                raise ProtocolError(
                    f"{layout.name} payload is {len(buf)} bytes, expected {static}"
                )
            return list(layout.struct.unpack(buf))
        if len(buf) < static:
            raise ProtocolError(
                f"{layout.name} payload is {len(buf)} bytes, shorter than its {static}-byte "
                "fixed part"
            )
        values: list[object] = list(layout.struct.unpack_from(buf, 0))
        tail = buf[static:]
        if layout.tail_kind == "vector":
            data_length = values.pop()
            if data_length != len(tail):
                raise ProtocolError(
                    f"{layout.name} data_length {data_length} disagrees with the {len(tail)} "
                    f"data bytes in a {len(buf)}-byte payload"
                )
            values.append(tail)
        else:
            values.append(tail.decode("latin-1"))
        return values


_M = TypeVar("_M", bound=_Message)

_REGISTRY: dict[int, Callable[[bytes | bytearray | memoryview], _Message]] = {}


def _message(name: str, tail_kind: str = "") -> Callable[[type[_M]], type[_M]]:
    """Attach brping's layout of message ``name`` to a dataclass and register it for decode.

    Raises ``RuntimeError`` at import if brping's id, name, field names or lengths disagree with
    the dataclass: the layouts are brping's, the dataclass only gives them types.
    """

    def attach(cls: type[_M]) -> type[_M]:
        message_id = cls.MESSAGE_ID
        definition = _DEFINITIONS.get(message_id)
        if definition is None or definition["name"] != name:
            raise RuntimeError(f"brping has no message {name!r} with id {message_id}")
        fmt = str(definition["format"])
        brping_fields = tuple(cast(tuple[str, ...], definition["field_names"]))
        ours = tuple(f.name for f in fields(cls))  # type: ignore[arg-type]
        if tail_kind == "vector":
            static, expected = ours[:-1], ours[:-1] + ("data_length", ours[-1])
            codes = fmt[:-1]
        elif tail_kind == "text":
            static, expected = ours[:-1], ours
            codes = fmt
        else:
            static, expected = ours, ours
            codes = fmt
        layout_struct = struct.Struct("<" + fmt)
        if (
            brping_fields != expected
            or len(codes) != len(static)
            or layout_struct.size != definition["payload_length"]
            or any(code not in _FORMAT_MAX for code in codes)
        ):
            raise RuntimeError(
                f"brping's {name} ({fmt!r}, {brping_fields}) does not match {cls.__name__} {ours}"
            )
        limits = tuple(_FORMAT_MAX[code] for code in codes)
        tail_field = ours[-1] if tail_kind else ""
        cls._LAYOUT = _Layout(name, layout_struct, static, limits, tail_kind, tail_field)
        _REGISTRY[message_id] = cls.unpack
        return cls

    return attach


@_message("ack")
@dataclass(frozen=True)
class Ack(_Message):
    """``ack`` (1): the device accepted message ``acked_id``."""

    MESSAGE_ID: ClassVar[int] = _brping.COMMON_ACK
    acked_id: int



@_message("nack", tail_kind="text")
@dataclass(frozen=True)
class Nack(_Message):
    """``nack`` (2): the device rejected ``nacked_id``; ``nack_message`` says why (char[])."""

    MESSAGE_ID: ClassVar[int] = _brping.COMMON_NACK
    nacked_id: int
    nack_message: str = ""



@_message("ascii_text", tail_kind="text")
@dataclass(frozen=True)
class AsciiText(_Message):
    """``ascii_text`` (3): a free text message (char[], not necessarily NUL-terminated)."""

    MESSAGE_ID: ClassVar[int] = _brping.COMMON_ASCII_TEXT
    ascii_message: str = ""



@_message("device_information")
@dataclass(frozen=True)
class DeviceInformation(_Message):
    """``device_information`` (4). ``device_type``: 0 unknown, 1 Ping Echosounder, 2 Ping360."""

    MESSAGE_ID: ClassVar[int] = _brping.COMMON_DEVICE_INFORMATION
    device_type: int
    device_revision: int
    firmware_version_major: int
    firmware_version_minor: int
    firmware_version_patch: int
    reserved: int = 0



@_message("protocol_version")
@dataclass(frozen=True)
class ProtocolVersion(_Message):
    """``protocol_version`` (5): the ping-protocol version the device speaks."""

    MESSAGE_ID: ClassVar[int] = _brping.COMMON_PROTOCOL_VERSION
    version_major: int
    version_minor: int
    version_patch: int
    reserved: int = 0



@_message("general_request")
@dataclass(frozen=True)
class GeneralRequest(_Message):
    """``general_request`` (6): ask the device to send message ``requested_id``."""

    MESSAGE_ID: ClassVar[int] = _brping.COMMON_GENERAL_REQUEST
    requested_id: int



@_message("device_data", tail_kind="vector")
@dataclass(frozen=True)
class DeviceData(_Message):
    """``device_data`` (2300): one echo profile and the settings it was taken with.

    Attributes
    ----------
    mode
        1 for Ping360.
    gain_setting
        0 low, 1 normal, 2 high.
    angle
        Head angle (grad, 0..399 on a healthy device; the wire allows any u16).
    transmit_duration
        µs.
    sample_period
        25 ns ticks.
    transmit_frequency
        kHz.
    number_of_samples
        Samples requested; ``len(data)`` is what came (0 for a ``transmit=0`` reply).
    data
        u8 intensities, first nearest the head. ``data_length`` on the wire is ``len(data)``.
    """

    MESSAGE_ID: ClassVar[int] = _brping.PING360_DEVICE_DATA
    mode: int
    gain_setting: int
    angle: int
    transmit_duration: int
    sample_period: int
    transmit_frequency: int
    number_of_samples: int
    data: bytes = b""

    @property
    def data_length(self) -> int:
        """The wire's ``data_length``: ``len(data)``."""
        return len(self.data)



@_message("auto_device_data", tail_kind="vector")
@dataclass(frozen=True)
class AutoDeviceData(_Message):
    """``auto_device_data`` (2301): a profile pushed during ``auto_transmit``.

    Fields as :class:`DeviceData`, plus the scan's ``start_angle``/``stop_angle`` (grad),
    ``num_steps`` (motor steps of 1 grad between pings) and ``delay`` (ms).
    """

    MESSAGE_ID: ClassVar[int] = _brping.PING360_AUTO_DEVICE_DATA
    mode: int
    gain_setting: int
    angle: int
    transmit_duration: int
    sample_period: int
    transmit_frequency: int
    start_angle: int
    stop_angle: int
    num_steps: int
    delay: int
    number_of_samples: int
    data: bytes = b""

    @property
    def data_length(self) -> int:
        """The wire's ``data_length``: ``len(data)``."""
        return len(self.data)



@_message("reset")
@dataclass(frozen=True)
class Reset(_Message):
    """``reset`` (2600): reboot; ``bootloader`` 1 stays in the bootloader."""

    MESSAGE_ID: ClassVar[int] = _brping.PING360_RESET
    bootloader: int = 0
    reserved: int = 0



@_message("transducer")
@dataclass(frozen=True)
class Transducer(_Message):
    """``transducer`` (2601): move to ``angle`` and, if ``transmit`` is 1, ping; the reply is
    ``device_data`` (empty data when ``transmit`` is 0). Units as :class:`DeviceData`."""

    MESSAGE_ID: ClassVar[int] = _brping.PING360_TRANSDUCER
    mode: int
    gain_setting: int
    angle: int
    transmit_duration: int
    sample_period: int
    transmit_frequency: int
    number_of_samples: int
    transmit: int = 1
    reserved: int = 0



@_message("auto_transmit")
@dataclass(frozen=True)
class AutoTransmit(_Message):
    """``auto_transmit`` (2602): scan ``start_angle``→``stop_angle`` pushing ``auto_device_data``
    (firmware newer than 3.3.0). Units as :class:`AutoDeviceData`."""

    MESSAGE_ID: ClassVar[int] = _brping.PING360_AUTO_TRANSMIT
    mode: int
    gain_setting: int
    transmit_duration: int
    sample_period: int
    transmit_frequency: int
    number_of_samples: int
    start_angle: int
    stop_angle: int
    num_steps: int
    delay: int



@_message("motor_off")
@dataclass(frozen=True)
class MotorOff(_Message):
    """``motor_off`` (2903): release the motor (and stop ``auto_transmit``); empty payload."""

    MESSAGE_ID: ClassVar[int] = _brping.PING360_MOTOR_OFF



Message = (
    Ack
    | Nack
    | AsciiText
    | DeviceInformation
    | ProtocolVersion
    | GeneralRequest
    | DeviceData
    | AutoDeviceData
    | Reset
    | Transducer
    | AutoTransmit
    | MotorOff
)
"""Any message this module can decode."""

MESSAGE_TYPES: tuple[type[Message], ...] = (
    Ack,
    Nack,
    AsciiText,
    DeviceInformation,
    ProtocolVersion,
    GeneralRequest,
    DeviceData,
    AutoDeviceData,
    Reset,
    Transducer,
    AutoTransmit,
    MotorOff,
)

PING_MESSAGE_IDS = frozenset({DeviceData.MESSAGE_ID, AutoDeviceData.MESSAGE_ID})
"""Ids of the messages that carry an echo profile."""


def decode_payload(message_id: int, payload: bytes | bytearray | memoryview) -> Message:
    """Decode ``payload`` as message ``message_id``.

    Raises
    ------
    ProtocolError
        For an id this module does not know, or a payload of the wrong length (including a
        ``data_length`` that disagrees with the payload).
    """
    unpack = _REGISTRY.get(message_id)
    if unpack is None:
        raise ProtocolError(f"unknown message id {message_id} ({len(payload)}-byte payload)")
    return cast(Message, unpack(payload))


def decode(packet: Packet) -> Message:
    """Decode a verified :class:`~sonar.protocol.Packet` into its message class.

    Raises
    ------
    ProtocolError
        As :func:`decode_payload`.
    """
    return decode_payload(packet.message_id, packet.payload)


def to_ping(msg: DeviceData | AutoDeviceData, t_ns: int) -> Ping:
    """The :class:`~sonar.ping.Ping` of a profile message, stamped ``t_ns``.

    The intensities are copied into a fresh uint8 array (the Ping does not alias the message).

    Raises
    ------
    ScanError
        From :class:`~sonar.ping.Ping` validation: ``angle`` ≥ 400 grad or ``sample_period`` 0.
        Callers count these and go on.
    """
    return Ping(
        t_ns=t_ns,
        angle_grad=msg.angle,
        sample_period_ticks=msg.sample_period,
        intensities=np.frombuffer(msg.data, dtype=np.uint8).copy(),
        transmit_duration_us=msg.transmit_duration,
        transmit_frequency_khz=msg.transmit_frequency,
        gain_setting=msg.gain_setting,
        mode=msg.mode,
    )
