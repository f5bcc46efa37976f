"""The RCX IR link layer: framing, toggle bit, echo, timeouts and retries.

This is the only module that sees bytes.  Callers hand it a request payload
(opcode + arguments) and the number of reply data bytes they expect, and get
the verified reply data back or a typed exception.  It knows nothing about
what the commands mean (:mod:`robot_clients.rcx.commands`) or about the
bridge's variables (:mod:`protocols.rcx.bridge_map`).

The protocol facts it relies on, from NQC's own sources (rcxlib) and Proudfoot's "RCX Internals",
each checked against the stock nqc 3.1 talking to a fake brick (tests/test_rcx_link.py):

* 2400 baud, 8 data bits, odd parity, 1 stop bit.
* Packet ``55 FF 00 | op ~op | d ~d ... | S ~S`` with S = (op + sum d) & 0xFF.
* The reply opcode is the complement of the request's; accept it when
  ``(reply & 0xF7) == (~sent & 0xF7)``.
* The brick ignores (re-acknowledges without acting) an opcode byte equal to
  the previous one, so a command equal to the last one sent goes out with
  bit 0x08 flipped.  A *retry* resends the same bytes: if the first copy did
  arrive, the brick acknowledges the repeat without running it twice.
* The serial tower echoes every byte; the USB tower does not.  The serial
  tower sleeps a few seconds after its last transmission and loses the first
  bytes sent while waking.

A tower whose device is gone (unplugged, or the emulator behind a pty killed)
fails at the OS level, not in the protocol: pyserial raises SerialException
(an OSError) from read and write, OSError from in_waiting and termios.error
from reset_input_buffer and flush.  Every one of them becomes
:class:`TowerLost`, naming the device, and is never retried.
"""

from __future__ import annotations

import contextlib
import os
import select
import termios
import time
from dataclasses import dataclass
from typing import Protocol

import serial

HEADER = b"\x55\xff\x00"
TOGGLE_BIT = 0x08
REPLY_MASK = 0xF7
BAUD = 2400
BITS_PER_BYTE = 11  # start + 8 data + odd parity + stop
BYTE_SECONDS = BITS_PER_BYTE / BAUD  # about 4.6 ms
USB_TOWER_PREFIX = "/dev/usb/legousbtower"
TOWER_SLEEP_S = 3.0  # the serial tower powers down a few seconds after its last transmission
_WAKE_PROBE = b"\x10\xfe\x10\xfe"
# What a hung-up port raises (see the module doc): termios.error is no OSError.
PORT_ERRORS = (OSError, termios.error)


class RcxError(Exception):
    """Anything that went wrong talking to the brick."""


class LinkError(RcxError):
    """The exchange itself failed (the brick may not even have seen it)."""


class NoReply(LinkError):
    """Nothing (or not enough) came back within the timeout."""


class EchoMismatch(LinkError):
    """The serial tower's echo differs from what was sent: the line is garbled."""


class CorruptReply(LinkError):
    """A reply arrived but failed its framing or byte-complement checks."""


class BadChecksum(CorruptReply):
    """A reply whose bytes are well-formed but whose checksum does not add up."""


class TowerLost(RcxError):
    """The tower's device failed at the OS level (gone, hung up): no retry can reach the brick through it."""


class Nak(RcxError):
    """The brick answered, with an error code (e.g. download without begin)."""

    def __init__(self, opcode: int, code: int, meaning: str = "") -> None:
        self.opcode, self.code = opcode, code
        super().__init__(f"opcode 0x{opcode:02x}: brick error {code}" + (f" ({meaning})" if meaning else ""))


def encode_packet(payload: bytes) -> bytes:
    """Frame ``opcode + data``: header, each byte with its complement, checksum and complement."""
    if not payload:
        raise ValueError("empty payload: a packet needs an opcode")
    checksum = sum(payload) & 0xFF
    body = bytearray(HEADER)
    for byte in (*payload, checksum):
        body += bytes((byte, byte ^ 0xFF))
    return bytes(body)


def reply_matches(sent_opcode: int, reply_opcode: int) -> bool:
    # NQC's rule: the toggle bit is not compared
    return (reply_opcode & REPLY_MASK) == (~sent_opcode & REPLY_MASK)


def decode_reply(buffer: bytes, sent_opcode: int, data_len: int) -> bytes | None:
    """The reply data in ``buffer`` (which may start with noise), or None if incomplete.

    Raises :class:`CorruptReply` / :class:`BadChecksum` for a reply that is
    complete but wrong: a byte not followed by its complement, a foreign
    opcode, or a checksum that does not match.  A value is never returned
    from a packet that failed a check.
    """
    start = buffer.find(HEADER)
    if start < 0:
        return None
    pairs = buffer[start + len(HEADER) :]
    wanted = 2 * (data_len + 2)
    if len(pairs) < wanted:
        return None
    values = []
    for i in range(0, wanted, 2):
        byte, complement = pairs[i], pairs[i + 1]
        if byte ^ complement != 0xFF:
            raise CorruptReply(f"reply byte {i // 2}: 0x{byte:02x} not followed by its complement (0x{complement:02x})")
        values.append(byte)
    opcode, data, checksum = values[0], bytes(values[1:-1]), values[-1]
    if not reply_matches(sent_opcode, opcode):
        raise CorruptReply(f"reply opcode 0x{opcode:02x} does not answer 0x{sent_opcode:02x}")
    if (opcode + sum(data)) & 0xFF != checksum:
        raise BadChecksum(f"reply checksum 0x{checksum:02x}, computed 0x{(opcode + sum(data)) & 0xFF:02x}")
    return data


class Port(Protocol):
    """What the link needs from a tower: raw bytes in and out."""

    def write(self, data: bytes) -> None: ...
    def read(self, size: int, deadline: float) -> bytes: ...
    def drain(self) -> None: ...
    def close(self) -> None: ...


_PTY_SLAVE_MAJORS = range(136, 144)  # Linux Unix98 pty slaves, /dev/pts/*


def _is_pty(path: str) -> bool:
    try:
        return os.major(os.stat(path).st_rdev) in _PTY_SLAVE_MAJORS
    except (OSError, ValueError):
        return False  # a pyserial URL such as loop://


class SerialPort:
    """A serial tower (or pty, or pyserial URL) through a ``serial.Serial``-like object."""

    POLL_S = 0.02  # read timeout: how late a deadline may be noticed

    def __init__(self, port: serial.SerialBase) -> None:
        self.port = port
        # Set once: pyserial reconfigures the line on every timeout change.
        if port.timeout is None or port.timeout > self.POLL_S:
            port.timeout = self.POLL_S

    @classmethod
    def open(cls, url: str) -> SerialPort:
        # A pseudo-terminal (an emulated brick) has no parity; Linux keeps
        # PARODD but drops PARENB there and then refuses the next tcsetattr
        # that asks for odd parity again, so a pty is opened without it.
        parity = serial.PARITY_NONE if _is_pty(url) else serial.PARITY_ODD
        return cls(
            serial.serial_for_url(
                url, baudrate=BAUD, bytesize=serial.EIGHTBITS, parity=parity,
                stopbits=serial.STOPBITS_ONE, timeout=cls.POLL_S,
            )
        )

    def write(self, data: bytes) -> None:
        self.port.write(data)
        self.port.flush()

    def read(self, size: int, deadline: float) -> bytes:
        got = bytearray()
        while len(got) < size:
            if time.monotonic() >= deadline:
                break
            got += self.port.read(size - len(got))
        return bytes(got)

    def drain(self) -> None:
        self.port.reset_input_buffer()

    def close(self) -> None:
        self.port.close()


class UsbTowerPort:
    """The LEGO USB tower's character device (no echo; the driver times reads out itself)."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.fd, view) :]

    def read(self, size: int, deadline: float) -> bytes:
        got = bytearray()
        while len(got) < size:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not select.select([self.fd], [], [], remaining)[0]:
                break
            try:
                chunk = os.read(self.fd, size - len(got))
            except BlockingIOError:
                continue
            got += chunk
        return bytes(got)

    def drain(self) -> None:
        while select.select([self.fd], [], [], 0)[0]:
            try:
                if not os.read(self.fd, 256):
                    return
            except BlockingIOError:
                return

    def close(self) -> None:
        os.close(self.fd)


@dataclass
class LinkStats:
    exchanges: int = 0  # successful request/reply exchanges
    retries: int = 0  # extra tries after a failed one
    failures: int = 0  # exchanges that ran out of tries
    bytes_sent: int = 0
    bytes_received: int = 0
    wakeups: int = 0


class RcxLink:
    """One IR tower, one brick.  Not thread-safe: one caller at a time.

    ``port``: a path or pyserial URL (``/dev/ttyUSB0``, ``/dev/pts/3``,
    ``loop://``), ``"usb"`` or a ``/dev/usb/legousbtower*`` path for the USB
    tower, or an already-open ``serial.Serial``-like object.  ``echo``
    defaults to True for serial ports and False for the USB tower.
    """

    def __init__(
        self,
        port: str | serial.SerialBase | Port,
        *,
        echo: bool | None = None,
        tries: int = 4,
        reply_timeout: float = 0.15,
        wake_tower: bool | None = None,
    ) -> None:
        if tries < 1:
            raise ValueError("tries must be >= 1")
        is_usb = isinstance(port, str) and (port == "usb" or port.startswith(USB_TOWER_PREFIX))
        # What TowerLost names: the path the caller gave (a stable udev or emulator link, not the pty it points to).
        self.device = port if isinstance(port, str) else str(getattr(port, "port", None) or type(port).__name__)
        if isinstance(port, str):
            with self._port_errors("cannot open the IR tower"):
                self.port: Port = UsbTowerPort(USB_TOWER_PREFIX + "0" if port == "usb" else port) if is_usb else SerialPort.open(port)
        elif hasattr(port, "reset_input_buffer"):
            self.port = SerialPort(port)
        else:
            self.port = port
        self.echo = (not is_usb) if echo is None else echo
        self.wake_tower = self.echo if wake_tower is None else wake_tower
        self.tries = tries
        self.reply_timeout = reply_timeout
        self.stats = LinkStats()
        self._last_opcode: int | None = None
        self._last_tx = float("-inf")

    # -- public API ---------------------------------------------------------
    def request(self, payload: bytes, reply_len: int, *, timeout: float | None = None) -> bytes:
        """Send ``opcode + args`` and return the reply's data bytes (``reply_len`` of them).

        Retries up to ``tries`` times on lost, garbled or mis-echoed packets
        and raises the last :class:`LinkError` if every try failed.
        """
        packet = self._framed(payload)
        last_error: LinkError | None = None
        for attempt in range(self.tries):
            if attempt:
                self.stats.retries += 1
            try:
                with self._port_errors():
                    data = self._exchange(packet, reply_len, timeout)
            except LinkError as exc:
                last_error = exc
                continue
            self.stats.exchanges += 1
            return data
        self.stats.failures += 1
        assert last_error is not None
        raise type(last_error)(f"{last_error} (after {self.tries} tries)") from last_error

    def send(self, payload: bytes) -> None:
        """Send a packet that gets no reply (SetMessage): no toggle, no retries."""
        packet = encode_packet(payload)
        with self._port_errors():
            self._maybe_wake()
            self.port.drain()
            self._write(packet)
            if self.echo:
                self._check_echo(packet)

    def wake(self, attempts: int = 5) -> None:
        """Wake a sleeping serial tower: FF, a pause, then probe bytes until they echo back."""
        with self._port_errors():
            for _ in range(attempts):
                self._write(b"\xff")
                time.sleep(0.02)
                self.port.drain()
                self._write(_WAKE_PROBE)
                echoed = self.port.read(len(_WAKE_PROBE), time.monotonic() + self.reply_timeout + len(_WAKE_PROBE) * BYTE_SECONDS)
                if echoed == _WAKE_PROBE:
                    self.stats.wakeups += 1
                    return
        raise NoReply(f"the IR tower did not wake up after {attempts} attempts (unplugged or no power?)")

    def close(self) -> None:
        try:
            self.port.close()
        except PORT_ERRORS:
            pass  # a hung-up port cannot be closed politely; its descriptor is released all the same

    def __enter__(self) -> RcxLink:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- internals ----------------------------------------------------------
    @contextlib.contextmanager
    def _port_errors(self, what: str = "lost the IR tower"):
        try:
            yield
        except PORT_ERRORS as exc:
            raise TowerLost(f"{what} {self.device} ({type(exc).__name__}: {exc})") from exc

    def _framed(self, payload: bytes) -> bytes:
        opcode = payload[0]
        if opcode == self._last_opcode:
            opcode ^= TOGGLE_BIT
        self._last_opcode = opcode
        return encode_packet(bytes((opcode,)) + payload[1:])

    def _exchange(self, packet: bytes, reply_len: int, timeout: float | None) -> bytes:
        self._maybe_wake()
        self.port.drain()
        self._write(packet)
        if self.echo:
            self._check_echo(packet)
        reply_bytes = len(HEADER) + 2 * (reply_len + 2)
        deadline = time.monotonic() + (self.reply_timeout if timeout is None else timeout) + reply_bytes * BYTE_SECONDS
        buffer = bytearray()
        while True:
            chunk = self.port.read(max(1, reply_bytes - len(buffer)), deadline)
            self.stats.bytes_received += len(chunk)
            buffer += chunk
            data = decode_reply(bytes(buffer), packet[3], reply_len)
            if data is not None:
                return data
            if time.monotonic() >= deadline:
                raise NoReply(
                    f"no reply to opcode 0x{packet[3]:02x} within the timeout"
                    + (f" ({len(buffer)} bytes: {bytes(buffer).hex(' ')})" if buffer else "")
                )

    def _check_echo(self, packet: bytes) -> None:
        echoed = self.port.read(len(packet), time.monotonic() + self.reply_timeout + len(packet) * BYTE_SECONDS)
        self.stats.bytes_received += len(echoed)
        if echoed != packet:
            if not echoed:
                raise NoReply("the serial tower echoed nothing (asleep, unplugged, or echo=False needed?)")
            # A garbled echo does not mean the brick missed the packet: its reply
            # may still be on the way.  Swallow it now, or the retry would read
            # it as its own echo and fail again (seen under load).
            self.stats.bytes_received += len(self.port.read(256, time.monotonic() + self.reply_timeout))
            raise EchoMismatch(f"sent {packet.hex(' ')}, tower echoed {echoed.hex(' ')}")

    def _write(self, data: bytes) -> None:
        self.port.write(data)
        self.stats.bytes_sent += len(data)
        self._last_tx = time.monotonic()

    def _maybe_wake(self) -> None:
        if self.wake_tower and time.monotonic() - self._last_tx > TOWER_SLEEP_S:
            self.wake()
