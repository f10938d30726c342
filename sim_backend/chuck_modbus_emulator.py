"""A Modbus RTU vacuum gripper (EPick register map, drivers/chuck_modbus_map.py) on a real pty.

``ModbusChuckEmulator`` is the RTU slave on the pty's master side; the real
pymodbus client (drivers/chuck_modbus.py) opens the slave path. Requests are
framed and decoded with pymodbus's own RTU framer and PDU classes; replies are
built with them too. The cup, its vacuum physics, the world's hooks, the pty
and the fault switches are the line emulator's (sim_backend/chuck_emulator.py
PtyChuck), so both chucks behave alike; only the protocol differs.

The gripper: rACT 0 -> 1 activates it (operational after ``activation_s``;
gSTA 3); with rGTO set, rPR below atmosphere grips (object detected once the
vacuum reaches rFR: gOBJ 1, or rPR: gOBJ 2), rPR at atmosphere releases
passively, above it actively (blow-off). No object within the grip timeout
(rSP) or a seal lost after detection gives gOBJ 3 (the generator stops
regulating after a timeout). ``ChuckFault.SUPPLY_LOST`` is an under-voltage
(gFLT 0xA, major): nothing is executed until it is cleared and rACT rises again.
Function codes: 4 (input registers 0x07D0..), 3 (read back the output
registers 0x03E8..), 16 (write the output registers); anything else is answered
with a Modbus exception. Requests for another device id get no answer (RS-485).
"""
from __future__ import annotations

import time

from pymodbus.framer import FramerRTU
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu.register_message import (ReadHoldingRegistersRequest, ReadHoldingRegistersResponse,
                                           ReadInputRegistersRequest, ReadInputRegistersResponse,
                                           WriteMultipleRegistersRequest, WriteMultipleRegistersResponse)

from drivers import chuck_modbus_map as mm
from sim_backend.chuck_emulator import ChuckFault, PtyChuck

ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE = 1, 2, 3
_MAX_BUFFER = 512  # bytes kept while hunting for a frame


class ModbusChuckEmulator(PtyChuck):
    """The device side of a Modbus RTU vacuum gripper on a pty, in a thread (see the module doc)."""

    def __init__(self, *args, device_id: int = mm.DEFAULT_DEVICE_ID, activation_s: float = 0.02,
                 **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.device_id = device_id
        self.activation_s = activation_s
        self._framer = FramerRTU(DecodePDU(is_server=True))
        self._buf = b""
        self._output = mm.encode_request(mm.Request(activate=False, mode=mm.MODE_AUTOMATIC))
        self._request = mm.decode_request(self._output)
        self._operational_at: float | None = None  # activation completes at this time
        self._major_fault = 0
        self._minor_fault = 0
        self._grip_started = 0.0
        self._detected = False  # an object was detected since the last grip request
        self._obj = mm.Obj.REGULATING

    # ------------------------------------------------------------ bytes in
    def _on_new_port(self) -> None:
        self._buf = b""

    def _on_bytes(self, data: bytes) -> None:
        events: list[str] = []
        with self._lock:
            self._update(events)
        self._finish(b"", events)
        if not data:
            return
        self._buf = (self._buf + data)[-_MAX_BUFFER:]
        while self._buf:
            try:
                used, pdu = self._framer.handleFrame(self._buf, 0, 0)
            except Exception:  # noqa: BLE001 - a frame pymodbus cannot decode: dropped like line noise
                used, pdu = len(self._buf), None
                self.rejected += 1
            self._buf = self._buf[used:]
            if pdu is None:
                if used:
                    self.rejected += 1  # a bad CRC: pymodbus dropped the buffer
                    continue
                return
            self._serve_request(pdu)

    def _serve_request(self, request: ModbusPDU) -> None:
        if request.dev_id != self.device_id:
            return  # another device on the bus
        events: list[str] = []
        with self._lock:
            if self._faults.take(ChuckFault.NO_REPLY):
                return
            reply = self._execute(request, events)
            reply.dev_id, reply.transaction_id = self.device_id, request.transaction_id
            out = self._outgoing([self._framer.buildFrame(reply)])
        self._finish(out, events)

    def _corrupt(self, frame: bytes) -> bytes:
        """Apply the reply faults that are switched on to one outgoing RTU frame."""
        out = frame
        if self._faults.take(ChuckFault.BAD_CHECKSUM):
            out = out[:-2] + bytes(b ^ 0x5A for b in out[-2:])
        if self._faults.take(ChuckFault.PARTIAL_LINE):
            out = out[: max(2, len(out) // 2)]
        if self._faults.take(ChuckFault.GARBAGE):
            out = self._noise() + out
        if self._faults.take(ChuckFault.DUPLICATE_REPLY):
            out = out + out
        return out

    # ------------------------------------------------------------ the gripper (lock held)
    def _execute(self, request: ModbusPDU, events: list[str]) -> ModbusPDU:
        fc = request.function_code
        if isinstance(request, ReadInputRegistersRequest):
            self._executed("read_input")
            regs = self._registers(mm.INPUT_ADDRESS, mm.encode_status(self._status(events)), request)
            return regs if isinstance(regs, ModbusPDU) else ReadInputRegistersResponse(registers=regs)
        if isinstance(request, ReadHoldingRegistersRequest):
            self._executed("read_output")
            regs = self._registers(mm.OUTPUT_ADDRESS, self._output, request)
            return regs if isinstance(regs, ModbusPDU) else ReadHoldingRegistersResponse(registers=regs)
        if isinstance(request, WriteMultipleRegistersRequest):
            start = request.address - mm.OUTPUT_ADDRESS
            if start < 0 or start + request.count > mm.REGISTERS:
                return ExceptionResponse(fc, ILLEGAL_ADDRESS)
            if len(request.registers) != request.count:
                return ExceptionResponse(fc, ILLEGAL_VALUE)
            self._executed("write")
            output = list(self._output)
            output[start:start + request.count] = request.registers
            self._apply(mm.decode_request(output), events)
            self._output = output
            return WriteMultipleRegistersResponse(address=request.address, count=request.count)
        return ExceptionResponse(fc, ILLEGAL_FUNCTION)

    @staticmethod
    def _registers(base: int, values: list[int], request: ModbusPDU) -> list[int] | ModbusPDU:
        start = request.address - base
        if start < 0 or start + request.count > len(values):
            return ExceptionResponse(request.function_code, ILLEGAL_ADDRESS)
        return values[start:start + request.count]

    def _apply(self, new: mm.Request, events: list[str]) -> None:
        """Act on newly written output registers (a repeat of the same write changes nothing)."""
        old, now = self._request, time.monotonic()
        self._request = new
        if not new.activate:
            self._operational_at = None
            if self._valve == "GRIP":
                self._cup_release(events, blow_off=False)  # deactivated: the generator stops
            return
        if not old.activate:  # rising edge of rACT: a reset; clears a major fault whose cause is gone
            if ChuckFault.SUPPLY_LOST not in self._faults:
                self._major_fault = 0
            self._minor_fault = 0
            self._operational_at = now + self.activation_s
        if ChuckFault.SUPPLY_LOST in self._faults:
            self._major_fault = 0xA  # under voltage
        if not new.regulate or self._major_fault:
            return
        if not self._operational(now):
            self._minor_fault = 0x7  # activation bit not set (not operational yet)
            return
        changed = (old.max_pressure_kpa != new.max_pressure_kpa or not old.regulate)
        if new.max_pressure_kpa < mm.ATMOSPHERE_KPA:
            if changed or self._valve != "GRIP":
                self._cup_grip(events)
                self._grip_started, self._detected, self._obj = now, False, mm.Obj.REGULATING
        elif changed or self._valve != "RELEASE":
            self._cup_release(events, blow_off=new.max_pressure_kpa > mm.ATMOSPHERE_KPA)
            self._obj = mm.Obj.REGULATING

    def _operational(self, now: float) -> bool:
        return self._operational_at is not None and now >= self._operational_at

    def _update(self, events: list[str]) -> None:
        """Object detection and the grip timeout, from the vacuum now."""
        if self._valve != "GRIP" or self._obj is mm.Obj.NO_OBJECT:
            return
        req, vacuum = self._request, self._vacuum_now()
        if vacuum >= mm.ATMOSPHERE_KPA - req.max_pressure_kpa:
            self._obj, self._detected = mm.Obj.DETECTED_MAX, True
        elif vacuum >= mm.ATMOSPHERE_KPA - req.min_pressure_kpa:
            self._obj, self._detected = mm.Obj.DETECTED_MIN, True
        elif self._detected:
            self._obj = mm.Obj.NO_OBJECT  # the object was lost (dropped, seal broken)
        elif req.timeout_s > 0 and time.monotonic() - self._grip_started >= req.timeout_s:
            self._obj = mm.Obj.NO_OBJECT  # nothing within the grip timeout: stop regulating
            self._minor_fault = 0x6
            self._cup_release(events, blow_off=False)
        else:
            self._obj = mm.Obj.REGULATING

    def _status(self, events: list[str]) -> mm.Status:
        self._update(events)
        if ChuckFault.SUPPLY_LOST in self._faults:
            self._major_fault = 0xA  # under voltage: reported at once, cleared by a reset once gone
        now = time.monotonic()
        req = self._request
        vas = {"GRIP": mm.Vas.GRIPPING, "RELEASE": mm.Vas.ACTIVE_RELEASE if req.max_pressure_kpa > mm.ATMOSPHERE_KPA
               else mm.Vas.PASSIVE_RELEASE}.get(self._valve, mm.Vas.STANDBY)
        if self._valve == "RELEASE" and self._vacuum_now() < 1.0:
            vas = mm.Vas.STANDBY
        obj = self._obj if self._valve == "GRIP" or self._obj is mm.Obj.NO_OBJECT else mm.Obj.REGULATING
        return mm.Status(activated=req.activate, mode=req.mode, regulating=req.regulate,
                         sta=mm.STA_OPERATIONAL if self._operational(now) else mm.STA_NOT_ACTIVATED,
                         obj=obj, vas=vas, fault=self._major_fault or self._minor_fault,
                         requested_kpa=req.max_pressure_kpa,
                         pressure_kpa=mm.byte_kpa(mm.ATMOSPHERE_KPA - self._noisy_vacuum_kpa()))
