"""Vacuum chuck on a serial line (pyserial), protocol in docs/chuck_protocol.md.

Every command is one transaction: a frame with a fresh sequence number, then
wait up to ``timeout_s`` for the reply echoing it; on silence, a NAK 3 (bad
checksum) or only garbage, the same frame (same seq, so the device does not
execute it twice) is sent again, ``retries`` times. Lines are resynced on
newlines and ``$``; frames with a bad checksum and replies to older sequence
numbers are dropped. A port that disappears (EIO, unplugged adapter) or a
device that stops answering latches a fault (``error()``); ``recover()``
reopens the port and says HELLO again.
"""
from __future__ import annotations

import termios
import time

import serial

from controller.config import ChuckConfig
from drivers import chuck_protocol as proto
from drivers.interfaces import Chuck, ChuckState, DriverConfigError, DriverError, LifecycleState
from drivers.lifecycle import LatchedLifecycle

#: what pyserial raises when a tty vanishes under it (termios.error is no OSError)
_PORT_ERRORS = (serial.SerialException, OSError, termios.error)
POLL_PERIOD_S = 0.004  # status polling while waiting for a grip/release confirmation
_READ_SLICE_S = 0.01  # serial read timeout; bounds how late a deadline is noticed


class ChuckNak(DriverError):
    """The chuck refused a command with a NAK code."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


class SerialChuck(LatchedLifecycle, Chuck):
    """``drivers.interfaces.Chuck`` over the line protocol on a tty (pyserial)."""

    def __init__(self, config: ChuckConfig, port: str | None = None) -> None:
        """From ``[chuck]``; ``port`` overrides ``config.port`` (e.g. the emulator's tty)."""
        super().__init__()
        self.port = port or config.port
        self.name = f"chuck {self.port}"
        self.baudrate = config.baudrate
        self.timeout_s = config.timeout_s  # per attempt
        self.retries = config.retries
        self.grip_vacuum_kpa = config.grip_vacuum_kpa
        self.release_vacuum_kpa = config.release_vacuum_kpa
        self.hold_vacuum_kpa = config.hold_threshold_kpa
        self.protocol = config.protocol
        self._serial: serial.Serial | None = None
        self._rx = proto.LineBuffer()
        self._seq = 0
        self._commanded = "none"
        self._holding = False  # a grip was confirmed and not released since
        self.device_name = ""
        #: counters for diagnostics: retries sent, lines dropped (garbage, bad checksum, stale seq)
        self.retries_sent = 0
        self.lines_dropped = 0

    # ------------------------------------------------------------ lifecycle (LatchedLifecycle)
    def _open(self) -> None:
        """Open the port and check the device answers HELLO."""
        if self.protocol != "line":
            raise DriverConfigError(f"chuck.protocol {self.protocol!r}: SerialChuck speaks the 'line' protocol only")
        try:
            self._serial = serial.Serial(self.port, self.baudrate, timeout=_READ_SLICE_S, write_timeout=1.0)
        except (*_PORT_ERRORS, ValueError) as exc:
            raise DriverConfigError(f"chuck.port {self.port!r}: cannot open: {exc}") from None
        self._rx.clear()
        self._hello()

    def _on_activate(self) -> None:
        self._status()  # the device answers and its reading parses

    def _on_recover(self) -> None:
        self._holding = False

    # ------------------------------------------------------------ commands
    def grip(self, timeout_s: float = 0.5) -> ChuckState:
        """Vacuum on, then wait until the reading crosses ``grip_vacuum_kpa``; DriverError if it does not."""
        with self._lock:
            self._require_ready()
            self._transact(proto.GRIP)
            self._commanded = "grip"
            self._holding = False
        done, state = self._wait(lambda s: s.vacuum_kpa >= self.grip_vacuum_kpa, timeout_s)
        if not done:
            raise DriverError(f"{self.name}: grip not confirmed: vacuum {state.vacuum_kpa:.1f} kPa "
                              f"below {self.grip_vacuum_kpa:.1f} kPa after {timeout_s:.2f} s (no part?)")
        with self._lock:
            self._holding = self._commanded == "grip"
        return state

    def release(self, timeout_s: float = 0.5) -> ChuckState:
        """Vacuum off (blow-off), then wait until the reading falls below ``release_vacuum_kpa``."""
        with self._lock:
            self._require_ready()
            self._transact(proto.RELEASE)
            self._commanded = "release"
            self._holding = False
        done, state = self._wait(lambda s: s.vacuum_kpa < self.release_vacuum_kpa, timeout_s)
        if not done:
            raise DriverError(f"{self.name}: release not confirmed: vacuum still {state.vacuum_kpa:.1f} kPa "
                              f"after {timeout_s:.2f} s")
        return state

    def read(self) -> ChuckState:
        """Poll the chuck. A held part whose vacuum falls below the hold threshold latches 'vacuum lost'."""
        with self._lock:
            self._require(LifecycleState.INACTIVE, LifecycleState.ACTIVE, LifecycleState.ERROR)
            return self._to_state(self._status())

    # ------------------------------------------------------------ internals
    def _to_state(self, status: proto.Status) -> ChuckState:
        # a confirmed grip holds down to the lower hold threshold, so a reading hovering
        # at the grip threshold does not latch a loss
        threshold = self.hold_vacuum_kpa if self._holding else self.grip_vacuum_kpa
        gripped = status.valve == "GRIP" and status.vacuum_kpa >= threshold
        if self._holding and self._commanded == "grip" and not gripped and self._fault is None:
            self._latch(f"vacuum lost while holding a part: {status.vacuum_kpa:.1f} kPa "
                        f"below {self.hold_vacuum_kpa:.1f} kPa")
            self._holding = False
        return ChuckState(self._commanded, gripped, status.vacuum_kpa, self._fault)

    def _wait(self, done, timeout_s: float) -> tuple[bool, ChuckState]:
        """Poll until ``done(state)`` or the timeout: (done, last state). The lock is taken per poll,
        so a monitor's read() is not held up for the whole confirmation."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                state = self._to_state(self._status())
            if done(state):
                return True, state
            if time.monotonic() >= deadline:
                return False, state
            time.sleep(POLL_PERIOD_S)

    def _status(self) -> proto.Status:
        reply = self._transact(proto.STATUS)
        try:
            return proto.parse_status(reply)
        except ValueError as exc:
            raise self._latch(f"malformed status reply: {exc}")

    def _hello(self) -> None:
        reply = self._transact(proto.HELLO)
        if len(reply.fields) != 3 or reply.fields[0] != proto.HELLO:
            raise self._latch(f"unexpected HELLO reply {reply.fields}")
        if reply.fields[2] != str(proto.PROTOCOL_VERSION):
            raise DriverError(f"{self.name}: device {reply.fields[1]!r} speaks protocol version "
                              f"{reply.fields[2]}, expected {proto.PROTOCOL_VERSION}")
        self.device_name = reply.fields[1]

    def _close(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except _PORT_ERRORS:
                pass
            self._serial = None

    def _transact(self, verb: str) -> proto.Message:
        """Send ``verb`` with a new seq and return the matching ACK/STAT; retries on silence."""
        if self._serial is None:
            raise self._latch("port is closed")
        self._seq = proto.next_seq(self._seq)
        frame = proto.encode(proto.Message(self._seq, verb))
        dropped_before = self.lines_dropped
        for attempt in range(self.retries + 1):
            if attempt:
                self.retries_sent += 1
            try:
                if not attempt:
                    # drop what earlier transactions left; on a retry keep it: a late reply to this
                    # seq (slow line, busy host) is as good as the one to the retry
                    self._serial.reset_input_buffer()
                    self._rx.clear()
                self._serial.write(frame)
                reply = self._await(self._seq, time.monotonic() + self.timeout_s)
            except serial.SerialTimeoutException:
                raise self._latch(f"write of {verb} timed out (device not reading?)") from None
            except _PORT_ERRORS as exc:
                self._close()
                raise self._latch(f"port gone: {exc}") from None
            if reply is None:
                continue
            if reply.verb == proto.NAK:
                code = int(reply.fields[0]) if reply.fields and reply.fields[0].isdigit() else -1
                if code == proto.NakCode.BAD_CHECKSUM:
                    continue  # our frame was corrupted on the line: send it again
                name = proto.NakCode(code).name if code in proto.NakCode._value2member_map_ else "unknown"
                raise ChuckNak(f"{self.name}: {verb} refused: NAK {code} ({name})", code)
            return reply
        garbled = self.lines_dropped - dropped_before
        raise self._latch(f"no reply to {verb} after {self.retries + 1} attempts of {self.timeout_s:.3f} s"
                          + (f" ({garbled} garbage/bad-checksum lines dropped)" if garbled else ""))

    def _await(self, seq: int, deadline: float) -> proto.Message | None:
        """Read lines until the reply to ``seq`` or the deadline; drop everything else."""
        assert self._serial is not None
        while time.monotonic() < deadline:
            data = self._serial.read(self._serial.in_waiting or 1)
            for line in self._rx.feed(data):
                msg = proto.decode_line(line)
                if isinstance(msg, proto.Message) and msg.seq == seq and msg.verb in (proto.ACK, proto.STAT, proto.NAK):
                    return msg
                if msg is not None or line.strip():
                    self.lines_dropped += 1
        return None


def open_chuck(config: ChuckConfig, port: str | None = None) -> Chuck:
    """The chuck driver ``[chuck] protocol`` names: SerialChuck ("line") or ModbusChuck ("modbus").
    ``port`` overrides ``config.port`` (e.g. an emulator's tty). Nothing is opened yet."""
    if config.protocol == "modbus":
        from drivers.chuck_modbus import ModbusChuck

        return ModbusChuck(config, port=port)
    return SerialChuck(config, port=port)
