"""A vacuum chuck that speaks docs/chuck_protocol.md on a real pseudo-terminal.

``ChuckEmulator.start()`` opens a pty pair, runs the device side in a thread
and returns a stable path (a symlink to the pty's slave, like a udev
``/dev/serial/by-id`` link) that the real pyserial driver opens. The vacuum
follows a first-order model: it rises over tens of ms towards ``sealed_kpa``
when the cup grips a part, towards ``open_kpa`` (a leak) when it grips
nothing, and decays to 0 on release.

The world model hooks in with two callables: ``has_part_under_tool()`` is
asked on each GRIP (does the cup seal?) and ``on_event(name)`` hears
"grip" ("grip_leaking" with a leak switched on: nothing is held), "release" and
"vacuum_lost".

Faults for the reliability work are switched with ``inject`` / ``clear``;
``port_gone()`` closes the pty (the host sees EIO, the link disappears) and
``restore_port()`` brings a new one up behind the same link.
"""
from __future__ import annotations

import abc
import enum
import logging
import math
import os
import random
import select
import tempfile
import threading
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from drivers import chuck_protocol as proto
from sim_backend.fault_switches import FaultSwitches

log = logging.getLogger(__name__)

#: commands kept in PtyChuck.executed (at least; twice as many at most)
EXECUTED_KEPT = 10_000
#: the serving thread's longest wait for bytes (s): how soon it notices stop()
IDLE_WAIT_S = 0.05


class ChuckFault(enum.Enum):
    NO_REPLY = "no_reply"  # commands are read but neither executed nor answered (hung device)
    DROP_REPLY = "drop_reply"  # command executed, its reply lost on the line
    GARBAGE = "garbage"  # random bytes (partial lines, binary noise) before each reply
    BAD_CHECKSUM = "bad_checksum"  # replies go out with a corrupted CRC
    PARTIAL_LINE = "partial_line"  # a reply is cut short before its newline
    DUPLICATE_REPLY = "duplicate_reply"  # each reply is sent twice
    VACUUM_LOSS = "vacuum_loss"  # one shot: the seal breaks now, or mid-transfer of the next grip
    LEAK = "leak"  # until cleared: the cup never seals (torn cup, hose off)
    SUPPLY_LOST = "supply_lost"  # no supply air: GRIP refused with NAK 4


@dataclass(frozen=True)
class VacuumModel:
    """First-order vacuum build-up and decay (kPa below ambient, seconds)."""

    sealed_kpa: float = 75.0  # steady vacuum with a part sealing the cup
    open_kpa: float = 6.0  # steady vacuum with the cup open (nothing gripped)
    rise_tau_s: float = 0.015
    fall_tau_s: float = 0.008  # release with blow-off pulse
    noise_kpa: float = 0.3


def vacuum_at(v0_kpa: float, target_kpa: float, tau_s: float, dt_s: float) -> float:
    """Vacuum ``dt_s`` after a step of the target, starting from ``v0_kpa`` (first-order lag)."""
    return target_kpa + (v0_kpa - target_kpa) * math.exp(-max(dt_s, 0.0) / tau_s)


class PtyChuck(abc.ABC):
    """A vacuum chuck's device side on a pty, in a thread: the pty and its link, the cup's vacuum
    physics, the world's hooks and the fault switches. A protocol subclass parses the bytes the
    host sends (``_on_bytes``) and answers through ``_write``; it grips and releases the cup with
    ``_cup_grip`` / ``_cup_release`` (lock held) and applies the reply faults to its frames."""

    def __init__(self, has_part_under_tool: Callable[[], bool] | None = None,
                 on_event: Callable[[str], None] | None = None,
                 model: VacuumModel = VacuumModel(), seed: int = 0,
                 link_dir: str | os.PathLike | None = None, vacuum_loss_after_s: float = 0.15) -> None:
        self._has_part = has_part_under_tool or (lambda: False)
        self.vacuum_loss_after_s = vacuum_loss_after_s
        self._on_event = on_event or (lambda name: None)
        self._model = model
        self._rng = random.Random(seed)
        self._own_dir = link_dir is None
        self._dir = Path(link_dir) if link_dir is not None else Path(tempfile.mkdtemp(prefix="deltacell-chuck-"))
        self.link_path = self._dir / "chuck-tty"
        self._lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._faults: FaultSwitches[ChuckFault] = FaultSwitches()
        # device state (guarded by _lock)
        self._valve = "NONE"
        self._sealed = False
        self._break_at: float | None = None  # an armed VACUUM_LOSS breaks the seal at this time
        self._v0 = 0.0
        self._t0 = time.monotonic()
        self._target = 0.0
        self._tau = model.fall_tau_s
        #: the commands executed, in order (names; the latest EXECUTED_KEPT to 2 x EXECUTED_KEPT: a soak
        #: polls for hours); retries answered from a dedup cache are not in it
        self.executed: list[str] = []
        #: frames received and dropped (bad checksum, malformed)
        self.rejected = 0

    def _executed(self, name: str) -> None:
        self.executed.append(name)
        if len(self.executed) > 2 * EXECUTED_KEPT:
            del self.executed[:EXECUTED_KEPT]

    @abc.abstractmethod
    def _on_bytes(self, data: bytes) -> None:
        """Bytes from the host (device thread; ``data`` may be empty: a poll tick)."""

    def _on_new_port(self) -> None:
        """A new pty came up: drop what the old one left half-received."""

    # ------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Open the pty and serve it; returns the tty path for the driver."""
        if self._thread is not None:
            return str(self.link_path)
        self._open_pty()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="chuck-emulator", daemon=True)
        self._thread.start()
        return str(self.link_path)

    def stop(self) -> None:
        """Stop the thread, close the pty and remove the link. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_pty()
        if self._own_dir:
            try:
                self._dir.rmdir()
            except OSError:
                pass

    def __enter__(self) -> "PtyChuck":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def port_gone(self) -> None:
        """The port disappears (cable pulled): pty closed, link removed."""
        with self._lock:
            self._close_pty()

    def restore_port(self) -> str:
        """A new pty behind the same link (the adapter re-enumerated)."""
        with self._lock:
            if self._master is None:
                self._open_pty()
        return str(self.link_path)

    # ------------------------------------------------------------ faults and state
    def inject(self, fault: ChuckFault, count: int | None = None) -> None:
        """Switch a fault on; reply faults affect the next ``count`` replies (None: until cleared).

        VACUUM_LOSS is one shot: a held part's seal breaks now; with nothing held,
        the next sealed grip breaks ``vacuum_loss_after_s`` after it (mid-transfer).
        """
        if fault is ChuckFault.VACUUM_LOSS:
            with self._lock:
                self._break_at = time.monotonic()
            self._tick()
            return
        with self._lock:
            self._faults.switch_on(fault, count)

    def clear(self, fault: ChuckFault | None = None) -> None:
        """Switch one fault (or all, an armed VACUUM_LOSS too) off."""
        with self._lock:
            self._faults.clear(fault)
            if fault in (None, ChuckFault.VACUUM_LOSS):
                self._break_at = None

    def vacuum_kpa(self) -> float:
        """The true vacuum now (no sensor noise)."""
        with self._lock:
            return self._vacuum_now()

    @property
    def valve(self) -> str:
        with self._lock:
            return self._valve

    # ------------------------------------------------------------ internals
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no newline translation, before anyone opens it
        self._master, self._slave = master, slave
        self._on_new_port()
        tmp = self._dir / "chuck-tty.new"
        if tmp.is_symlink():
            tmp.unlink()
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.link_path)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        if self.link_path.is_symlink():
            self.link_path.unlink()

    def _serve(self) -> None:
        while not self._stop.is_set():
            master = self._master
            if master is None:
                time.sleep(0.005)
                continue
            try:
                ready, _, _ = select.select([master], [], [], self._wait_s())
                data = os.read(master, 4096) if ready else b""
            except (OSError, ValueError):  # closed under us by port_gone()
                time.sleep(0.005)
                continue
            self._on_bytes(data)
            self._tick()

    def _wait_s(self) -> float:
        """How long the serving thread may wait for bytes: until an armed seal break is due, else
        IDLE_WAIT_S (how soon it notices ``stop``). Each wake-up takes the cell host's GIL."""
        due = self._break_at
        if due is None or not (self._valve == "GRIP" and self._sealed):  # armed for the next grip: bytes wake it
            return IDLE_WAIT_S
        return min(IDLE_WAIT_S, max(0.0, due - time.monotonic()))

    def _tick(self) -> None:
        """Break the seal when an armed vacuum loss is due."""
        with self._lock:
            due = self._break_at is not None and time.monotonic() >= self._break_at
            if not due or not (self._valve == "GRIP" and self._sealed):
                return
            self._break_at = None
            self._sealed = False
            self._retarget(self._model.open_kpa, self._model.rise_tau_s)
        self._notify("vacuum_lost")

    def _outgoing(self, frames: list[bytes]) -> bytes:
        """The bytes that go out for reply ``frames`` (lock held): lost (DROP_REPLY) or as ``_corrupt`` makes them."""
        if self._faults.take(ChuckFault.DROP_REPLY):
            return b""
        return b"".join(self._corrupt(f) for f in frames)

    def _corrupt(self, frame: bytes) -> bytes:
        """Apply the reply faults that are switched on to one outgoing frame (lock held; default: none)."""
        return frame

    def _finish(self, out: bytes, events: list[str]) -> None:
        """After a request (lock released): tell the world its events, then send ``out``."""
        for name in events:
            self._notify(name)
        self._write(out)

    def _write(self, out: bytes) -> None:
        """Send ``out`` to the host (device thread; lost if the port is gone)."""
        master = self._master
        if out and master is not None:
            try:
                os.write(master, out)
            except OSError:
                pass

    def _noise(self) -> bytes:
        """4..39 random bytes without a newline, sometimes followed by one (GARBAGE)."""
        noise = bytes(self._rng.randrange(256) for _ in range(self._rng.randrange(4, 40)))
        return noise.replace(b"\n", b"") + (b"\n" if self._rng.random() < 0.5 else b"")

    def _noisy_vacuum_kpa(self) -> float:
        """What the vacuum sensor reads now (lock held): the true vacuum plus noise, never negative."""
        return max(self._vacuum_now() + self._rng.gauss(0.0, self._model.noise_kpa), 0.0)

    def _cup_grip(self, events: list[str]) -> None:
        """Vacuum on (lock held): the cup seals if a part is under it and no leak is switched on."""
        if self._valve != "GRIP":
            self._valve = "GRIP"
            self._sealed = self._part_under_tool() and ChuckFault.LEAK not in self._faults
            if self._sealed and self._break_at is not None:
                self._break_at = time.monotonic() + self.vacuum_loss_after_s
            m = self._model
            self._retarget(m.sealed_kpa if self._sealed else m.open_kpa, m.rise_tau_s)
            # a leaking cup over a part holds nothing: the world must not attach it ("grip_leaking")
            events.append("grip_leaking" if ChuckFault.LEAK in self._faults else "grip")

    def _cup_release(self, events: list[str], blow_off: bool = True) -> None:
        """Vacuum off (lock held), with a blow-off pulse or (``blow_off`` False) passively, 3x slower."""
        if self._valve != "RELEASE":
            self._valve = "RELEASE"
            self._sealed = False
            tau = self._model.fall_tau_s * (1.0 if blow_off else 3.0)
            self._retarget(0.0, tau)
            events.append("release")

    def _part_under_tool(self) -> bool:
        try:
            return bool(self._has_part())
        except Exception:  # noqa: BLE001 - a failing hook means no seal, not a dead device
            log.exception("chuck emulator: has_part_under_tool failed")
            return False

    def _notify(self, name: str) -> None:
        """Tell the listener; a failing listener is logged, it must not stop the device thread."""
        try:
            self._on_event(name)
        except Exception:  # noqa: BLE001
            log.exception("chuck emulator: the %r listener failed", name)

    def _vacuum_now(self) -> float:
        return vacuum_at(self._v0, self._target, self._tau, time.monotonic() - self._t0)

    def _retarget(self, target_kpa: float, tau_s: float) -> None:
        now = time.monotonic()
        self._v0 = vacuum_at(self._v0, self._target, self._tau, now - self._t0)
        self._t0, self._target, self._tau = now, target_kpa, tau_s


class ChuckEmulator(PtyChuck):
    """The device side of the line protocol (docs/chuck_protocol.md) on a pty, in a thread."""

    DEVICE_NAME = "deltacell-chuck-emu"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._rx = proto.LineBuffer()
        self._last: tuple[bytes, list[bytes]] | None = None  # (request body, reply frames) for dedup

    def _on_new_port(self) -> None:
        self._rx.clear()

    def _on_bytes(self, data: bytes) -> None:
        for line in self._rx.feed(data):
            self._handle(line)

    def _handle(self, line: bytes) -> None:
        msg = proto.decode_line(line)
        if msg is None:
            return
        events: list[str] = []
        with self._lock:
            if self._faults.take(ChuckFault.NO_REPLY):
                return
            if isinstance(msg, proto.BadFrame):
                self.rejected += 1
                if msg.reason != "bad checksum" or msg.seq is None:
                    return
                replies = [proto.encode(proto.Message(msg.seq, proto.NAK, (str(int(proto.NakCode.BAD_CHECKSUM)),)))]
            else:
                body = line[line.rfind(b"$") + 1:line.rfind(b"*")]
                if self._last is not None and self._last[0] == body:
                    replies = self._last[1]  # a retry: answer again, do not execute twice
                else:
                    replies = [proto.encode(self._execute(msg, events))]
                    self._last = (body, replies)
            out = self._outgoing(replies)
        self._finish(out, events)

    def _corrupt(self, frame: bytes) -> bytes:
        """Apply the reply faults that are switched on to one outgoing frame."""
        out = frame
        if self._faults.take(ChuckFault.BAD_CHECKSUM):
            star = out.rfind(b"*")
            crc = int(out[star + 1:star + 5], 16) ^ 0x5A5A
            out = out[:star + 1] + f"{crc:04X}".encode() + b"\n"
        if self._faults.take(ChuckFault.PARTIAL_LINE):
            out = out[: max(2, len(out) // 2)]  # no newline: the host must resync on the next frame
        if self._faults.take(ChuckFault.GARBAGE):
            out = self._noise() + out
        if self._faults.take(ChuckFault.DUPLICATE_REPLY):
            out = out + out
        return out

    def _execute(self, msg: proto.Message, events: list[str]) -> proto.Message:
        """Run one command (lock held); the reply to send."""
        self._executed(msg.verb)
        if msg.verb not in proto.COMMANDS:
            return proto.Message(msg.seq, proto.NAK, (str(int(proto.NakCode.UNKNOWN_COMMAND)),))
        if msg.fields:
            return proto.Message(msg.seq, proto.NAK, (str(int(proto.NakCode.BAD_ARGUMENT)),))
        if msg.verb == proto.HELLO:
            self._last = None
            return proto.Message(msg.seq, proto.ACK, (proto.HELLO, self.DEVICE_NAME, str(proto.PROTOCOL_VERSION)))
        if msg.verb == proto.STATUS:
            return proto.status_reply(msg.seq, self._valve, self._noisy_vacuum_kpa())
        if msg.verb == proto.GRIP:
            if ChuckFault.SUPPLY_LOST in self._faults:
                return proto.Message(msg.seq, proto.NAK, (str(int(proto.NakCode.DEVICE_FAULT)),))
            self._cup_grip(events)
            return proto.Message(msg.seq, proto.ACK, (proto.GRIP,))
        self._cup_release(events)
        return proto.Message(msg.seq, proto.ACK, (proto.RELEASE,))
