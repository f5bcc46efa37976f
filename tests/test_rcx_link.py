"""The RCX IR link: bytes exactly as nqc sends them, and nothing wrong ever accepted."""

from __future__ import annotations

import os
import shutil
import subprocess
import termios
import threading
import time
import tty

import pytest
import serial

from robot_clients.rcx.commands import Rcx, Source
from protocols.rcx.bridge_map import BRIDGE_SOURCE, load_bridge_map
from robot_clients.rcx.link import (
    BadChecksum,
    CorruptReply,
    EchoMismatch,
    Nak,
    NoReply,
    RcxLink,
    TowerLost,
    decode_reply,
    encode_packet,
)
from protocols.rcx.rcxfile import FragmentKind, RcxFileError, load_rcx, parse_rcx

NQC = shutil.which("nqc")

GET_VALUE_REPLY = bytes.fromhex("55ff00ed1205fa00fff20d")  # reference: GetValue answered 5


def frame(payload_hex: str) -> bytes:
    return encode_packet(bytes.fromhex(payload_hex))


class ScriptedPort:
    """A tower without echo whose replies are scripted; records what is written."""

    def __init__(self, *replies: bytes) -> None:
        self.replies = list(replies)
        self.writes: list[bytes] = []
        self.pending = b""

    def write(self, data: bytes) -> None:
        self.writes.append(bytes(data))
        if data.startswith(b"\x55\xff\x00") and self.replies:
            self.pending += self.replies.pop(0)

    def read(self, size: int, deadline: float) -> bytes:
        chunk, self.pending = self.pending[:size], self.pending[size:]
        return chunk

    def drain(self) -> None:
        self.pending = b""

    def close(self) -> None:
        pass


def scripted(*replies: bytes, tries: int = 4) -> tuple[Rcx, ScriptedPort]:
    port = ScriptedPort(*replies)
    return Rcx(RcxLink(port, echo=False, tries=tries, reply_timeout=0.01)), port


def opcodes(writes: list[bytes]) -> list[int]:
    return [w[3] for w in writes if w.startswith(b"\x55\xff\x00")]


# -- framing and toggling ------------------------------------------------------


def test_set_variable_is_framed_exactly_like_nqc_raw():
    rcx, port = scripted(frame("eb"))
    rcx.set_variable(3, 5)  # nqc -raw 1403020500
    assert port.writes == [bytes.fromhex("55ff0014eb03fc02fd05fa00ff1ee1")]


def test_the_reference_get_value_reply_decodes_low_byte_first():
    rcx, port = scripted(GET_VALUE_REPLY)
    assert rcx.get_value(Source.VARIABLE, 3) == 5
    assert port.writes == [frame("120003")]


def test_get_value_is_signed_16_bit():
    rcx, _ = scripted(frame("ed18fc"), frame("ed3412"))
    assert rcx.get_variable(15) == -1000
    assert rcx.get_variable(15) == 0x1234


def test_set_message_matches_nqc_msg_and_expects_no_reply():
    rcx, port = scripted()
    rcx.set_message(5)
    assert port.writes == [bytes.fromhex("55ff00f70805fafc03")]


def test_four_set_variables_in_a_row_toggle_14_1c_14_1c():
    rcx, port = scripted(*[frame("eb")] * 4)
    for value in range(4):
        rcx.set_variable(0, value)
    assert opcodes(port.writes) == [0x14, 0x1C, 0x14, 0x1C]


def test_the_toggle_flips_only_when_the_opcode_repeats():
    rcx, port = scripted(frame("eb"), frame("ef"), frame("eb"), frame("eb"))
    rcx.set_variable(0, 1)
    rcx.alive()
    rcx.set_variable(0, 2)
    rcx.set_variable(0, 3)
    assert opcodes(port.writes) == [0x14, 0x10, 0x14, 0x1C]


def test_a_toggled_request_accepts_the_toggled_reply():
    rcx, _ = scripted(frame("eb"), frame("e3"))  # ~0x14, ~0x1c
    rcx.set_variable(0, 1)
    rcx.set_variable(0, 2)


# -- retries and typed errors --------------------------------------------------


def test_a_reply_with_a_bad_checksum_is_retried_with_the_same_bytes():
    bad = bytearray(GET_VALUE_REPLY)
    bad[-2:] = bytes((0xF3, 0x0C))  # wrong checksum, complement consistent
    rcx, port = scripted(bytes(bad), GET_VALUE_REPLY)
    assert rcx.get_variable(3) == 5
    assert len(port.writes) == 2 and port.writes[0] == port.writes[1]  # a retry is not toggled
    assert rcx.link.stats.retries == 1


def test_a_reply_that_keeps_failing_its_checksum_raises_bad_checksum():
    bad = bytearray(GET_VALUE_REPLY)
    bad[-2:] = bytes((0xF3, 0x0C))
    rcx, port = scripted(*[bytes(bad)] * 4)
    with pytest.raises(BadChecksum):
        rcx.get_variable(3)
    assert len(port.writes) == 4 and rcx.link.stats.failures == 1


def test_silence_raises_no_reply_after_the_bounded_tries():
    rcx, port = scripted(tries=3)
    with pytest.raises(NoReply):
        rcx.alive()
    assert len(port.writes) == 3


def test_a_brick_error_code_is_a_nak():
    rcx, _ = scripted(frame("ba06"))
    with pytest.raises(Nak) as caught:
        rcx.transfer(1, b"\x10")
    assert caught.value.code == 6


def test_no_single_corrupted_byte_in_a_reply_is_accepted_as_a_value():
    for position in range(len(GET_VALUE_REPLY)):
        for flip in range(1, 256):
            corrupted = bytearray(GET_VALUE_REPLY)
            corrupted[position] ^= flip
            try:
                data = decode_reply(bytes(corrupted), 0x12, 2)
            except CorruptReply:
                continue
            assert data is None, f"byte {position} ^ 0x{flip:02x} accepted as {data!r}"


def test_a_corrupted_reply_then_a_good_one_yields_the_good_value():
    corrupted = bytearray(GET_VALUE_REPLY)
    corrupted[5] ^= 0x40  # data byte no longer the complement's partner
    rcx, _ = scripted(bytes(corrupted), GET_VALUE_REPLY)
    assert rcx.get_variable(3) == 5


def test_a_reply_to_another_opcode_is_refused():
    with pytest.raises(CorruptReply):
        decode_reply(frame("ef"), 0x14, 0)  # Alive's reply is no answer to SetVariable


# -- a real pseudo-terminal with a tower and brick behind it -------------------


class FakeBrick(threading.Thread):
    """Serial tower + brick on the master side of a pty: echoes, parses, answers.

    Only as much brick as these tests need: variables, the ignore-repeated-
    opcode rule, and program download.  ``corrupt_echoes`` garbles that many
    echoes (a collision on the IR line); ``drop_replies`` loses that many
    replies after the brick has acted.
    """

    def __init__(self, echo: bool = True) -> None:
        super().__init__(daemon=True)
        self.master, slave = os.openpty()
        tty.setraw(self.master)
        self.path = os.ttyname(slave)
        self._slave = slave
        self.echo = echo
        self.corrupt_echoes = 0
        self.drop_replies = 0
        self.reply_delay = 0.0  # seconds between echo and reply (a slow brick, or a loaded PC)
        self.hang_up_on_packet = False  # the tower is unplugged as the next packet arrives: no echo, no reply, no device
        self.applied: list[bytes] = []  # payloads the brick acted on (not ignored as repeats)
        self.variables = [0] * 32
        self.packets: list[bytes] = []  # payloads received, opcode first
        self.received = bytearray()  # every byte, as sent
        self.downloads: dict[tuple[int, int], bytearray] = {}
        self._download: tuple[int, int] | None = None
        self._last_opcode: int | None = None
        self._stop = threading.Event()

    def wait_for_bytes(self, count: int, timeout: float = 5.0) -> bytes:
        """What the brick has received once it holds ``count`` bytes (or at the timeout).

        A sender without a reply to wait for (nqc -msg, SetMessage) may return
        before this thread has read its last bytes off the pty.
        """
        deadline = time.monotonic() + timeout
        while len(self.received) < count and time.monotonic() < deadline:
            time.sleep(0.005)
        return bytes(self.received)

    def run(self) -> None:
        buffer = bytearray()
        while not self._stop.is_set():
            try:
                chunk = os.read(self.master, 256)
            except OSError:
                return
            # Record before echoing: a command without a reply (SetMessage)
            # returns on its echo, and the test then reads ``received``.
            buffer += chunk
            self.received += chunk
            if self.hang_up_on_packet and b"\x55\xff\x00" in buffer:
                self.close()
                return
            if self.echo:
                echoed = bytearray(chunk)
                if self.corrupt_echoes and echoed.startswith(b"\x55"):
                    self.corrupt_echoes -= 1
                    echoed[-1] ^= 0x01
                try:
                    os.write(self.master, bytes(echoed))
                except OSError:
                    return  # closed by the test meanwhile (the tower is gone)
            while (payload := self._take_packet(buffer)) is not None:
                self._answer(payload)

    def _take_packet(self, buffer: bytearray) -> bytes | None:
        start = buffer.find(b"\x55\xff\x00")
        if start < 0:
            return None
        pairs = buffer[start + 3 :]
        if len(pairs) < 2:
            return None
        opcode = pairs[0]
        n_args = 1 if opcode == 0xF7 else opcode & 0x07  # SetMessage breaks the low-3-bits rule
        if opcode & 0xF7 == 0x45 and len(pairs) >= 10:
            n_args = 4 + int.from_bytes(bytes((pairs[6], pairs[8])), "little") + 1
        elif opcode & 0xF7 == 0x45:
            return None
        wanted = 2 * (1 + n_args + 1)
        if len(pairs) < wanted:
            return None
        payload = bytes(pairs[0 : wanted - 2 : 2])
        del buffer[: start + 3 + wanted]
        return payload

    def _answer(self, payload: bytes) -> None:
        self.packets.append(payload)
        opcode, args = payload[0], payload[1:]
        repeated = opcode == self._last_opcode
        self._last_opcode = opcode
        if not repeated:
            self.applied.append(payload)
        base = opcode & 0xF7
        data = b""
        if base == 0x14 and not repeated:
            self.variables[args[0]] = int.from_bytes(args[2:4], "little", signed=True)
        elif base == 0x12:
            data = self.variables[args[1]].to_bytes(2, "little", signed=True)
        elif base in (0x25, 0x35):
            self._download = (base, args[1])
            self.downloads[self._download] = bytearray()
            data = b"\x00"
        elif base == 0x45:
            if not repeated and self._download is not None:
                self.downloads[self._download] += args[4:-1]
            data = b"\x00"
        elif base == 0xF7:
            return
        if self.drop_replies:
            self.drop_replies -= 1
            return
        if self.reply_delay:
            time.sleep(self.reply_delay)
        os.write(self.master, encode_packet(bytes((~opcode & 0xFF,)) + data))

    def close(self) -> None:
        if self._stop.is_set():
            return  # hung up already
        self._stop.set()
        os.close(self._slave)
        os.close(self.master)


@pytest.fixture
def brick():
    fake = FakeBrick()
    fake.start()
    yield fake
    fake.close()


@pytest.fixture
def rcx(brick):
    link = RcxLink(brick.path, reply_timeout=0.5)  # generous: a stall under load must not add a retry the test counts
    yield Rcx(link)
    link.close()


def test_echo_is_skipped_on_a_real_pty(brick, rcx):
    rcx.set_variable(15, -1234)
    assert rcx.get_variable(15) == -1234
    assert brick.variables[15] == -1234
    assert rcx.link.stats.wakeups == 1  # the first exchange woke the tower


def test_a_garbled_echo_is_detected_and_the_packet_resent(brick, rcx):
    rcx.alive()
    brick.corrupt_echoes = 1
    rcx.set_variable(4, 77)
    assert rcx.get_variable(4) == 77
    assert rcx.link.stats.retries == 1
    brick.corrupt_echoes = rcx.link.tries
    with pytest.raises(EchoMismatch):
        rcx.alive()


def test_a_reply_still_in_flight_after_a_garbled_echo_is_not_read_as_the_retry_s_echo(brick, rcx):
    # The brick got the packet although its echo was garbled, and answers a
    # little later.  The link must swallow that reply before it retries;
    # before it did, the retry read the reply as its own echo (CI under load).
    rcx.alive()
    brick.reply_delay = 0.1
    brick.corrupt_echoes = 1
    rcx.set_variable(4, 78)
    assert rcx.get_variable(4) == 78
    assert rcx.link.stats.retries == 1


def test_the_usb_tower_has_no_echo():
    fake = FakeBrick(echo=False)
    fake.start()
    try:
        with RcxLink(fake.path, echo=False, reply_timeout=0.5) as link:
            rcx = Rcx(link)
            rcx.set_variable(2, 9)
            assert rcx.get_variable(2) == 9
            assert link.stats.wakeups == 0
    finally:
        fake.close()


def test_a_loopback_line_echoes_but_nobody_answers():
    with RcxLink("loop://", reply_timeout=0.02, tries=2, wake_tower=False) as link:
        with pytest.raises(NoReply):
            Rcx(link).alive()
        assert link.stats.failures == 1


# -- a tower whose device is gone (issue 29) ----------------------------------------


def test_a_tower_whose_pty_is_gone_raises_tower_lost_naming_it_and_no_retry_is_wasted():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    # No wake-up first: as for a daemon mid-trial, whose tower was awake, each exchange starts by draining the input.
    with RcxLink(path, reply_timeout=0.05, wake_tower=False) as link:
        os.close(master)  # the emulator behind the pty is killed: both its ends close
        os.close(slave)
        with pytest.raises(TowerLost, match=path) as lost:
            Rcx(link).get_variable(3)
        # pyserial's reset_input_buffer on a hung-up pty: the error that crashed the daemon
        assert isinstance(lost.value.__cause__, termios.error)
        assert link.stats.retries == 0
        with pytest.raises(TowerLost, match=path):
            Rcx(link).set_message(7)  # SetMessage, which gets no reply, too


def test_a_tower_unplugged_mid_exchange_raises_tower_lost(brick, rcx):
    rcx.alive()
    brick.hang_up_on_packet = True
    with pytest.raises(TowerLost, match=brick.path) as lost:
        rcx.set_variable(4, 5)
    # Written, then the device is gone: pyserial's flush (tcdrain, termios.error) or the echo's read
    # (SerialException, an OSError) fails, whichever comes first.
    assert isinstance(lost.value.__cause__, (serial.SerialException, termios.error))


def test_a_tower_whose_device_path_does_not_exist_cannot_be_opened_and_says_so(tmp_path):
    missing = str(tmp_path / "tower")  # a udev name whose device is unplugged
    with pytest.raises(TowerLost, match=f"cannot open the IR tower {missing}"):
        RcxLink(missing)


def test_a_command_retried_after_a_lost_reply_is_run_once(brick, rcx):
    # The brick ignores an opcode byte equal to its last one, and a retry
    # resends the same bytes, so a lost reply cannot make a command act twice.
    rcx.alive()
    brick.drop_replies = 1
    rcx.set_variable(4, 9)
    assert brick.packets[-1] == brick.packets[-2] == bytes.fromhex("1404020900")
    assert brick.applied.count(bytes.fromhex("1404020900")) == 1
    assert rcx.link.stats.retries == 1


@pytest.mark.skipif(NQC is None, reason="the nqc compiler is not installed (Debian package `nqc`)")
def test_our_bytes_equal_the_real_nqcs_for_raw_and_msg(brick, rcx):
    for args in (["-raw", "1403020500"], ["-msg", "5"]):
        result = subprocess.run([NQC, "-TRCX", f"-S{brick.path}", *args], capture_output=True, text=True, timeout=20)
        assert result.returncode == 0, result.stdout + result.stderr
    expected = bytes.fromhex("55ff0010ef10ef" "55ff0014eb03fc02fd05fa00ff1ee1" "55ff00f70805fafc03")
    nqc_bytes = brick.wait_for_bytes(len(expected))
    assert nqc_bytes == expected
    brick.received.clear()
    rcx.link.wake_tower = False
    rcx.alive()
    rcx.set_variable(3, 5)
    rcx.set_message(5)
    assert brick.wait_for_bytes(len(expected)) == nqc_bytes


# -- .rcx files and download ---------------------------------------------------


@pytest.fixture(scope="module")
def bridge_image(tmp_path_factory):
    if NQC is None:
        pytest.skip("the nqc compiler is not installed (Debian package `nqc`)")
    out = tmp_path_factory.mktemp("rcx") / "bridge.rcx"
    result = subprocess.run([NQC, "-TRCX", f"-O{out}", str(BRIDGE_SOURCE)], capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stdout + result.stderr
    return load_rcx(out), out


def test_the_bridge_rcx_from_nqc_parses(bridge_image):
    image, path = bridge_image
    assert image.version == 0x0102 and image.target == 0
    assert [(f.kind, f.index) for f in image.tasks] == [(FragmentKind.TASK, 0)]
    assert len(image.subs) == 3
    assert image.tasks[0].code.startswith(bytes.fromhex("13070207e187"))  # main's power/direction preamble
    names = {s.name for s in image.symbols}
    assert {"main", "decode_raw", "drive_left", "drive_right"} <= names
    mapped = set(load_bridge_map().variables.values())
    assert not set(image.variables().values()) & mapped
    with pytest.raises(RcxFileError):
        parse_rcx(path.read_bytes()[:40])


def test_download_sends_every_fragment_in_numbered_20_byte_chunks(brick, rcx, bridge_image):
    image, _ = bridge_image
    rcx.download_program(image)
    for fragment in image.fragments:
        base = 0x25 if fragment.kind is FragmentKind.TASK else 0x35
        assert bytes(brick.downloads[(base, fragment.index)]) == fragment.code
    first = [p[0] & 0xF7 for p in brick.packets[:4]]
    assert first == [0x10, 0x50, 0x40, 0x70]  # alive, stop all, delete tasks, delete subs
    task = image.tasks[0]
    begin = next(i for i, p in enumerate(brick.packets) if p[0] & 0xF7 == 0x25)
    n_chunks = -(-len(task.code) // 20)
    chunks = brick.packets[begin + 1 : begin + 1 + n_chunks]
    sequences = [int.from_bytes(p[1:3], "little") for p in chunks]
    assert sequences == [*range(1, n_chunks), 0]
    assert [p[0] for p in chunks[:4]] == [0x45, 0x4D, 0x45, 0x4D]
    assert all(sum(p[5:-1]) & 0xFF == p[-1] for p in chunks)  # block checksum


def test_download_sends_the_same_packets_as_nqc_d(bridge_image):
    image, _ = bridge_image
    theirs, ours = FakeBrick(), FakeBrick()
    theirs.start()
    ours.start()
    try:
        result = subprocess.run(
            [NQC, "-TRCX", f"-S{theirs.path}", "-d", str(BRIDGE_SOURCE)], capture_output=True, text=True, timeout=60
        )
        assert result.returncode == 0, result.stdout + result.stderr
        with RcxLink(ours.path, reply_timeout=0.5) as link:
            Rcx(link).download_program(image)
        assert ours.packets == theirs.packets[: len(ours.packets)]
        assert theirs.packets[len(ours.packets) :] == [b"\x30"]  # nqc ends by reading the battery
    finally:
        theirs.close()
        ours.close()

