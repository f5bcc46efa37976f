"""The device side of SLCAN (the LAWICEL ASCII protocol of CANUSB/CAN232 and
CANable adapters): what sits at the far end of a USB-CAN adapter's serial line.

    with SlcanDevice.open_pty() as device:      # or SlcanDevice.open_tcp(0)
        print(device.channel)                   # "/dev/pts/N" or "socket://127.0.0.1:PORT"
        message = device.recv(timeout=1.0)      # a frame the host transmitted
        device.send(can.Message(arbitration_id=0x300, data=..., is_extended_id=False))

The host opens it as any adapter: ``can.Bus(interface="slcan", channel=
device.channel, bitrate=500000, sleep_after_open=0)``.  The device is a
python-can-style link (``send``/``recv``) for whatever sits on the CAN side,
here the board emulator (board.py).

Two layers:

* ``SlcanAdapter`` is pure: bytes from the host in, reply bytes and frames
  for the bus out; frames from the bus in, bytes for the host out.  One
  handler per command letter (``_COMMANDS``).
* ``SlcanDevice`` puts an adapter on a transport (``PtyPort``, ``TcpPort``)
  and runs one I/O thread.

What python-can's slcan driver (can/interfaces/slcan.py, 4.6) does, and so
what this answers: at open ``C``, ``S6``, an empty line (its "no data
bitrate" code), ``O``, then ``O`` again; at shutdown ``C``.  It never waits
for an answer: replies (``\\r``, ``z\\r``, ``\\a``) land in its read buffer
and are skipped by its parser, which splits on ``\\r`` and ``\\a``.  Frames
to the host are ``tIIILDD..\\r`` (``T`` for 29-bit ids, ``r``/``R`` remote).

As on a LAWICEL adapter: ``S``/``s``/``Z``/``M``/``m`` only while the channel
is closed, ``O``/``L`` only from closed, frames and ``F`` only while open,
BEL otherwise.  ``O``/``L`` with no ``S`` before it (python-can's slcan without
``bitrate=``) opens at the adapter's default, 125 kbit/s as on a CANable 2.0
(``unset_bitrate``; None refuses it with BEL, as a LAWICEL CANUSB does); either
way a warning names the fix, ``bitrate=500000``.  As on a CANable, ``C`` on a closed channel is OK (python-can
sends it first thing).  An empty line is OK (the LAWICEL manual's advice to
send a few CRs to flush a half-typed command).  ``S7`` is 800 kbit/s
(LAWICEL; python-can maps it to 750 kbit/s, both are rare).

The bus side has a bitrate (500 kbit/s, the contract's): an adapter set to
another one sees only error frames, so no frame passes either way and the
bus-error flag of ``F`` is set.  A pseudo-terminal and a socket have no baud
rate; the serial speed the host asks for is ignored.
"""

from __future__ import annotations

import enum
import errno
import logging
import os
import queue
import select
import socket
import threading
import time
import tty
from dataclasses import dataclass, field
from typing import Callable, Protocol

import can

log = logging.getLogger(__name__)

OK = b"\r"
ERROR = b"\a"  # BEL
MAX_LINE = 64  # the longest valid command is a T frame: 1 + 8 + 1 + 16 = 26 characters
OUTPUT_LIMIT_BYTES = 64 * 1024  # the adapter's FIFO towards the host
DEFAULT_BUS_BITRATE = 500_000
# The bit rate a CANable 2.0 runs at when the host opens it without an S command (its
# firmware's README: "S4 - Set nominal bitrate to 125k (default)").  A LAWICEL CANUSB
# refuses such an O instead (BEL): ``unset_bitrate=None``.
CANABLE_DEFAULT_BITRATE = 125_000
TIMESTAMP_WRAP_MS = 60_000  # LAWICEL time stamps count milliseconds modulo one minute

# LAWICEL "Sn": the standard bit rates.
BITRATE_CODES: dict[str, int] = {
    "0": 10_000, "1": 20_000, "2": 50_000, "3": 100_000, "4": 125_000,
    "5": 250_000, "6": 500_000, "7": 800_000, "8": 1_000_000,
}


class SlcanError(ValueError):
    """A malformed command or frame line; the adapter answers BEL."""


class ChannelMode(enum.Enum):
    CLOSED = "closed"
    NORMAL = "open"  # "O"
    LISTEN_ONLY = "listen"  # "L": receives, never transmits


class StatusFlag(enum.IntFlag):
    """The bits of the LAWICEL ``F`` reply."""

    RX_FIFO_FULL = 0x01
    TX_FIFO_FULL = 0x02
    ERROR_WARNING = 0x04
    DATA_OVERRUN = 0x08
    ERROR_PASSIVE = 0x20
    ARBITRATION_LOST = 0x40
    BUS_ERROR = 0x80


# -- frame lines ------------------------------------------------------------------
def format_frame(message: can.Message, timestamp_ms: int | None = None) -> bytes:
    """One frame as the adapter sends it to the host, ``\\r`` included."""
    if message.is_fd:
        raise SlcanError("CAN FD frames are not part of classic SLCAN")
    letter = ("R" if message.is_extended_id else "r") if message.is_remote_frame else ("T" if message.is_extended_id else "t")
    ident = f"{message.arbitration_id:08X}" if message.is_extended_id else f"{message.arbitration_id:03X}"
    data = "" if message.is_remote_frame else bytes(message.data).hex().upper()
    stamp = "" if timestamp_ms is None else f"{timestamp_ms % TIMESTAMP_WRAP_MS:04X}"
    return f"{letter}{ident}{message.dlc:d}{data}{stamp}".encode("ascii") + OK


def parse_frame(line: str) -> can.Message:
    """A ``t``/``T``/``r``/``R`` command line (without ``\\r``) as a message; SlcanError if malformed."""
    letter = line[:1]
    extended, remote = letter in "TR", letter in "rR"
    id_digits = 8 if extended else 3
    head = 1 + id_digits + 1
    if letter not in ("t", "T", "r", "R") or len(line) < head:
        raise SlcanError(f"not a frame: {line!r}")
    arbitration_id, dlc = _hex(line[1 : 1 + id_digits]), _hex(line[head - 1])
    if arbitration_id > (0x1FFFFFFF if extended else 0x7FF) or dlc > 8:
        raise SlcanError(f"identifier or length out of range: {line!r}")
    data_digits = 0 if remote else 2 * dlc
    if len(line) != head + data_digits:
        raise SlcanError(f"wrong length for DLC {dlc}: {line!r}")
    data = bytes.fromhex(line[head:]) if data_digits else b""
    return can.Message(arbitration_id=arbitration_id, is_extended_id=extended, is_remote_frame=remote, dlc=dlc, data=data)


def _code_of(bitrate: int) -> str:
    """The ``S`` code of a standard bit rate ("6" for 500 kbit/s)."""
    return next((code for code, rate in BITRATE_CODES.items() if rate == bitrate), "?")


def _hex(digits: str) -> int:
    if not digits or any(c not in "0123456789abcdefABCDEF" for c in digits):
        raise SlcanError(f"not hexadecimal: {digits!r}")
    return int(digits, 16)


# -- the adapter (pure) --------------------------------------------------------------
@dataclass
class HostInput:
    """What a chunk of host bytes produced: bytes to answer with, frames for the bus."""

    reply: bytes = b""
    frames: list[can.Message] = field(default_factory=list)


@dataclass(frozen=True)
class AdapterIdentity:
    hardware_version: str = "10"  # "V" answers V<hw><sw>, two decimal digits each
    software_version: str = "13"
    firmware_detail: str = "EVOHIL-SLCAN-1"  # "v"
    serial_number: str = "EV01"  # "N": four characters on LAWICEL adapters


class SlcanAdapter:
    """The command interpreter of an SLCAN adapter, without I/O."""

    def __init__(
        self,
        bus_bitrate: int = DEFAULT_BUS_BITRATE,
        identity: AdapterIdentity = AdapterIdentity(),
        clock: Callable[[], float] = time.monotonic,
        unset_bitrate: int | None = CANABLE_DEFAULT_BITRATE,
    ) -> None:
        self.bus_bitrate = bus_bitrate
        # What an O with no S before it opens at; None: refused, as a LAWICEL adapter does.
        if unset_bitrate is not None and unset_bitrate not in BITRATE_CODES.values():
            raise ValueError(f"an adapter's default bit rate is one of {sorted(BITRATE_CODES.values())} bit/s, not {unset_bitrate}")
        self.unset_bitrate = unset_bitrate
        self.identity = identity
        self._clock = clock
        self._partial = bytearray()
        self._overlong = False
        self.reset()

    def reset(self) -> None:
        """Power-on state (also: a new host connected)."""
        self.mode = ChannelMode.CLOSED
        self.bitrate: int | None = None  # None: never set; -1: a BTR register value ("s")
        self.timestamps = False
        self.flags = StatusFlag(0)
        self._partial.clear()
        self._overlong = False

    # -- host -> adapter
    def feed(self, data: bytes) -> HostInput:
        """Bytes from the host: complete lines are executed, a partial one is kept for later."""
        result = HostInput()
        for byte in data:
            if byte == 0x0D:  # CR ends a command
                reply, frame = (ERROR, None) if self._overlong else self._execute_bytes(bytes(self._partial))
                self._partial.clear()
                self._overlong = False
                result.reply += reply
                if frame is not None:
                    result.frames.append(frame)
            elif byte == 0x0A:  # a terminal's CRLF: the LF means nothing
                continue
            elif len(self._partial) < MAX_LINE:
                self._partial.append(byte)
            else:  # line noise without a CR: forget it, answer BEL when the CR comes
                self._overlong = True
        return result

    def _execute_bytes(self, line: bytes) -> tuple[bytes, can.Message | None]:
        try:
            return self.execute(line.decode("ascii"))
        except (UnicodeDecodeError, SlcanError) as exc:
            log.debug("slcan: BEL for %r (%s)", line, exc)
            return ERROR, None

    def execute(self, line: str) -> tuple[bytes, can.Message | None]:
        """One command line (no CR): the reply bytes and a frame for the bus, if any.  Raises SlcanError."""
        if not line:
            return OK, None
        handler = _COMMANDS.get(line[0])
        if handler is None:
            raise SlcanError(f"unknown command {line[0]!r}")
        return handler(self, line)

    # -- adapter -> host
    def frame_for_host(self, message: can.Message) -> bytes | None:
        """A frame seen on the bus as the host gets it, or None when the adapter is off the bus."""
        if not self.on_bus or message.is_error_frame or message.is_fd:
            return None
        stamp = int(self._clock() * 1000) if self.timestamps else None
        return format_frame(message, stamp)

    @property
    def on_bus(self) -> bool:
        """Open at the bus's bit rate: frames pass."""
        return self.mode is not ChannelMode.CLOSED and self.bitrate == self.bus_bitrate

    def note_overrun(self) -> None:
        self.flags |= StatusFlag.DATA_OVERRUN

    # -- command handlers: (self, line) -> (reply, frame or None)
    def _require(self, *modes: ChannelMode) -> None:
        if self.mode not in modes:
            raise SlcanError(f"not allowed while the channel is {self.mode.value}")

    def _set_bitrate(self, line: str) -> tuple[bytes, None]:
        self._require(ChannelMode.CLOSED)
        if len(line) != 2 or line[1] not in BITRATE_CODES:
            raise SlcanError(f"no such bit rate: {line!r}")
        self.bitrate = BITRATE_CODES[line[1]]
        return OK, None

    def _closed_hex_argument(self, line: str, digits: int) -> int:
        """The hex argument of a set-up command (``sxxyy``, ``Mxxxxxxxx``), allowed while closed."""
        self._require(ChannelMode.CLOSED)
        if len(line) != 1 + digits:
            raise SlcanError(f"{line[0]} takes {digits} hex digits: {line!r}")
        return _hex(line[1:])

    def _set_bit_timing_register(self, line: str) -> tuple[bytes, None]:
        self._closed_hex_argument(line, 4)
        self.bitrate = -1  # a custom BTR0/BTR1 pair: we do not model which rate it means
        return OK, None

    def _open(self, line: str, mode: ChannelMode) -> tuple[bytes, None]:
        self._require(ChannelMode.CLOSED)
        if len(line) != 1:
            raise SlcanError(f"{line[0]} takes no argument: {line!r}")
        defaulted = self.bitrate is None
        if defaulted:
            # python-can's slcan without bitrate= sends O alone.  Said at warning level: the host
            # sees only silence, whichever way a real adapter takes it (issue 28).
            fix = f"open the channel with bitrate={self.bus_bitrate} (python-can) or send S{_code_of(self.bus_bitrate)} before {line}"
            if self.unset_bitrate is None:
                log.warning("slcan: refused %s: no bit rate was set (no S command), as a LAWICEL adapter refuses it; %s", line, fix)
                raise SlcanError("open needs a bit rate first")
            log.warning("slcan: %s with no bit rate set (no S command): the adapter runs at its default, %d bit/s (a CANable 2.0's is 125000)%s; %s",
                        line, self.unset_bitrate, "" if self.unset_bitrate == self.bus_bitrate else f", and the bus at {self.bus_bitrate} bit/s: no frame passes", fix)
            self.bitrate = self.unset_bitrate
        self.mode = mode
        if self.bitrate != self.bus_bitrate:
            if not defaulted:  # said above already
                log.warning("slcan: opened at %s bit/s on a %d bit/s bus: only error frames", self.bitrate, self.bus_bitrate)
            self.flags |= StatusFlag.BUS_ERROR
        return OK, None

    def _close(self, line: str) -> tuple[bytes, None]:
        self.mode = ChannelMode.CLOSED
        return OK, None

    def _transmit(self, line: str) -> tuple[bytes, can.Message | None]:
        self._require(ChannelMode.NORMAL)
        message = parse_frame(line)
        ack = b"Z\r" if message.is_extended_id else b"z\r"
        if self.bitrate != self.bus_bitrate:
            self.flags |= StatusFlag.BUS_ERROR
            return ack, None  # the adapter takes it; on the wire nobody acknowledges
        return ack, message

    def _status_flags(self, line: str) -> tuple[bytes, None]:
        self._require(ChannelMode.NORMAL, ChannelMode.LISTEN_ONLY)
        reply = f"F{int(self.flags):02X}".encode() + OK
        self.flags = StatusFlag(0)  # reading the flags clears them
        return reply, None

    def _version(self, line: str) -> tuple[bytes, None]:
        return f"V{self.identity.hardware_version}{self.identity.software_version}".encode() + OK, None

    def _firmware_detail(self, line: str) -> tuple[bytes, None]:
        return f"v{self.identity.firmware_detail}".encode() + OK, None

    def _serial_number(self, line: str) -> tuple[bytes, None]:
        return f"N{self.identity.serial_number}".encode() + OK, None

    def _timestamps(self, line: str) -> tuple[bytes, None]:
        self._require(ChannelMode.CLOSED)
        if line not in ("Z0", "Z1"):
            raise SlcanError(f"Z0 or Z1 expected: {line!r}")
        self.timestamps = line == "Z1"
        return OK, None

    def _acceptance_filter(self, line: str) -> tuple[bytes, None]:
        # Accepted and not applied: the board's few identifiers all pass the default open filter.
        self._closed_hex_argument(line, 8)
        return OK, None


_COMMANDS: dict[str, Callable[[SlcanAdapter, str], tuple[bytes, can.Message | None]]] = {
    "S": SlcanAdapter._set_bitrate,
    "s": SlcanAdapter._set_bit_timing_register,
    "O": lambda adapter, line: adapter._open(line, ChannelMode.NORMAL),
    "L": lambda adapter, line: adapter._open(line, ChannelMode.LISTEN_ONLY),
    "C": SlcanAdapter._close,
    "t": SlcanAdapter._transmit,
    "T": SlcanAdapter._transmit,
    "r": SlcanAdapter._transmit,
    "R": SlcanAdapter._transmit,
    "F": SlcanAdapter._status_flags,
    "V": SlcanAdapter._version,
    "v": SlcanAdapter._firmware_detail,
    "N": SlcanAdapter._serial_number,
    "Z": SlcanAdapter._timestamps,
    "M": SlcanAdapter._acceptance_filter,
    "m": SlcanAdapter._acceptance_filter,
}


# -- transports ---------------------------------------------------------------------
HOST_CHANGED = None  # what Port.read returns when a host connected or went away


class Port(Protocol):
    """The adapter's serial line, seen from the device: file descriptors to select on."""

    channel: str  # what the host passes to can.Bus(interface="slcan", channel=...)

    def read_fds(self) -> list[int]: ...
    def read(self, fd: int) -> bytes | None: ...  # None (HOST_CHANGED): reset the adapter
    def write_fd(self) -> int | None: ...  # None: no host to write to
    def write(self, data: bytes) -> int: ...  # bytes taken (0 if none fit)
    def close(self) -> None: ...


class PtyPort:
    """A pseudo-terminal: the host opens the slave path as a serial port; we hold both ends
    so a host that closes and reopens it finds the device still there."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line editing, no CR -> LF translation
        os.set_blocking(self.master, False)
        self.channel = os.ttyname(self.slave)

    def read_fds(self) -> list[int]:
        return [self.master]

    def read(self, fd: int) -> bytes | None:
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:  # no slave open (we hold it, but be safe)
                return b""
            raise

    def write_fd(self) -> int | None:
        return self.master

    def write(self, data: bytes) -> int:
        try:
            return os.write(self.master, data)
        except BlockingIOError:
            return 0

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpPort:
    """A TCP listener on 127.0.0.1 for ``socket://`` channels: one host at a time, like a USB adapter."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1") -> None:
        self._listener = socket.create_server((host, port))
        self._listener.setblocking(False)
        self.port = self._listener.getsockname()[1]
        self.channel = f"socket://{host}:{self.port}"
        self._client: socket.socket | None = None

    def read_fds(self) -> list[int]:
        # The client first: a host that hung up is noticed before a new one is accepted.
        return ([self._client.fileno()] if self._client else []) + [self._listener.fileno()]

    def read(self, fd: int) -> bytes | None:
        if fd == self._listener.fileno():
            return self._accept()
        assert self._client is not None
        try:
            data = self._client.recv(4096)
        except BlockingIOError:
            return b""
        except OSError:
            data = b""
        if data:
            return data
        self._drop_client()
        return HOST_CHANGED

    def _accept(self) -> bytes | None:
        try:
            connection, _ = self._listener.accept()
        except BlockingIOError:
            return b""
        if self._client is not None and self._client_alive():  # the adapter is taken: a second host is turned away
            connection.close()
            return b""
        self._drop_client()
        connection.setblocking(False)
        # Without it Nagle holds each short reply for the host's delayed ACK: ~44 ms a round trip.
        connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._client = connection
        return HOST_CHANGED

    def _client_alive(self) -> bool:
        assert self._client is not None
        try:
            return self._client.recv(1, socket.MSG_PEEK) != b""
        except BlockingIOError:
            return True  # connected, nothing to read
        except OSError:
            return False

    def _drop_client(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def write_fd(self) -> int | None:
        return self._client.fileno() if self._client else None

    def write(self, data: bytes) -> int:
        if self._client is None:
            return len(data)  # nobody listening: the bytes go nowhere
        try:
            return self._client.send(data)
        except BlockingIOError:
            return 0
        except OSError:  # reset by the host; the next read sees it gone
            return len(data)

    def close(self) -> None:
        self._drop_client()
        self._listener.close()


# -- the device ---------------------------------------------------------------------
class SlcanDevice:
    """An SLCAN adapter on a port, and the CAN side of it as a python-can-like link.

    One I/O thread answers the host and writes frames to it.  ``send`` (the
    bus side transmitting towards the host) queues a frame while the adapter
    is on the bus; when the host does not read and the FIFO is full it waits
    up to ``timeout`` (a CAN controller waiting for a free mailbox), then
    drops the frame and sets the overrun flag.
    """

    def __init__(self, port: Port, adapter: SlcanAdapter | None = None) -> None:
        self.port = port
        self.adapter = adapter if adapter is not None else SlcanAdapter()
        self._from_host: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._output = bytearray()
        self._lock = threading.Condition()
        self._wake_read, self._wake_write = os.pipe()
        os.set_blocking(self._wake_read, False)
        os.set_blocking(self._wake_write, False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"slcan {port.channel}", daemon=True)
        self._thread.start()

    @classmethod
    def open_pty(cls, adapter: SlcanAdapter | None = None) -> "SlcanDevice":
        return cls(PtyPort(), adapter)

    @classmethod
    def open_tcp(cls, port: int = 0, adapter: SlcanAdapter | None = None) -> "SlcanDevice":
        """On 127.0.0.1:port (0: a free port; see ``channel`` for the one taken)."""
        return cls(TcpPort(port), adapter)

    @property
    def channel(self) -> str:
        return self.port.channel

    # -- the CAN side (python-can's BusABC.send/recv shape)
    def send(self, msg: can.Message, timeout: float | None = 0.5) -> None:
        """Put a frame on the bus towards the host; lost silently if the adapter is off the bus."""
        deadline = time.monotonic() + (timeout or 0.0)
        with self._lock:
            line = self.adapter.frame_for_host(msg)
            if line is None:
                return
            while len(self._output) + len(line) > OUTPUT_LIMIT_BYTES:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    self.adapter.note_overrun()
                    log.debug("slcan: host not reading, frame 0x%X lost", msg.arbitration_id)
                    return
                self._lock.wait(left)
            self._output += line
        self._wake()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame the host transmitted, or None after ``timeout`` seconds."""
        try:
            return self._from_host.get(timeout=timeout)
        except queue.Empty:
            return None

    # -- I/O thread
    def _wake(self) -> None:
        try:
            os.write(self._wake_write, b"x")
        except BlockingIOError:
            pass  # already awake

    def _serve(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                write_fd = self.port.write_fd() if self._output else None
            readable, writable, _ = select.select(
                [self._wake_read, *self.port.read_fds()], [write_fd] if write_fd is not None else [], [], 0.2
            )
            for fd in readable:
                if fd == self._wake_read:
                    self._drain_wake_pipe()
                else:
                    self._from_port(fd)
            if writable:
                self._to_port()

    def _drain_wake_pipe(self) -> None:
        try:
            while os.read(self._wake_read, 512):
                pass
        except BlockingIOError:
            pass

    def _from_port(self, fd: int) -> None:
        data = self.port.read(fd)
        with self._lock:
            if data is HOST_CHANGED:
                self.adapter.reset()
                self._output.clear()
                self._lock.notify_all()
                return
            result = self.adapter.feed(data)
            self._output += result.reply
        for message in result.frames:
            self._from_host.put(message)

    def _to_port(self) -> None:
        with self._lock:
            written = self.port.write(bytes(self._output))
            del self._output[:written]
            self._lock.notify_all()

    # -- lifetime
    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake()
        with self._lock:
            self._lock.notify_all()
        self._thread.join(timeout=2.0)
        self.port.close()
        os.close(self._wake_read)
        os.close(self._wake_write)

    shutdown = close  # python-can's name

    def __enter__(self) -> "SlcanDevice":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


__all__ = [
    "AdapterIdentity", "ChannelMode", "HostInput", "PtyPort", "SlcanAdapter", "SlcanDevice", "SlcanError",
    "StatusFlag", "TcpPort", "format_frame", "parse_frame",
]
