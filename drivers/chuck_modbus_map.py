"""The register map of a Modbus RTU vacuum gripper, after the Robotiq EPick (docs/chuck_protocol.md).

Pure encoders/decoders shared by the driver (drivers/chuck_modbus.py) and the
emulator (sim_backend/chuck_modbus_emulator.py). Each 16-bit register carries
two bytes, the first in the high half.

Output ("robot output", written with function 16 from 0x03E8, 3 registers):

    byte 0  action request: bit 0 rACT (activate), bits 1-2 rMOD (0 automatic, 1 advanced),
            bit 3 rGTO (regulate: follow the request), bit 4 rATR (automatic release)
    byte 1  reserved            byte 2  reserved
    byte 3  rPR  max vacuum/pressure request, kPa absolute (100 = atmosphere, below: vacuum,
                 above: release with pressure)
    byte 4  rSP  grip timeout, 0.1 s (advanced mode)
    byte 5  rFR  min vacuum, kPa absolute: object detected once the pressure is at or below it

Input ("robot input", read with function 4 from 0x07D0, 3 registers):

    byte 0  gripper status: bit 0 gACT, bits 1-2 gMOD, bit 3 gGTO, bits 4-5 gSTA
            (0 not activated, 3 operational), bits 6-7 gOBJ (0 regulating, 1 object detected at
            the min vacuum, 2 at the max vacuum, 3 no object: lost, dropped or grip timeout)
    byte 1  gVAS actuator status, bits 0-1 (0 standby, 1 gripping, 2 passive release, 3 active release)
    byte 2  gFLT fault, bits 0-3 (0 none; 0x3..0x7 priority, 0x8..0x9 minor, 0xA..0xF major:
            a major fault needs a reset, a rising edge of rACT)
    byte 3  gPR  echo of rPR            byte 4  gPO  actual pressure, kPa absolute
    byte 5  reserved
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

OUTPUT_ADDRESS = 0x03E8
INPUT_ADDRESS = 0x07D0
REGISTERS = 3
DEFAULT_DEVICE_ID = 9  # Robotiq's factory default
ATMOSPHERE_KPA = 100  # absolute pressure the map counts from
RELEASE_PRESSURE_KPA = 255  # rPR for an active release (pressure above atmosphere: blow-off)

MODE_AUTOMATIC, MODE_ADVANCED = 0, 1
STA_NOT_ACTIVATED, STA_OPERATIONAL = 0, 3


class Obj(enum.IntEnum):
    """gOBJ: object detection."""

    REGULATING = 0
    DETECTED_MIN = 1
    DETECTED_MAX = 2
    NO_OBJECT = 3


class Vas(enum.IntEnum):
    """gVAS: what the vacuum generator is doing."""

    STANDBY = 0
    GRIPPING = 1
    PASSIVE_RELEASE = 2
    ACTIVE_RELEASE = 3


#: gFLT codes and names (Robotiq's EPick fault list)
FAULTS = {0x0: "no fault", 0x3: "porous material detected", 0x5: "action delayed", 0x6: "grip timeout",
          0x7: "activation bit not set", 0x8: "high temperature", 0x9: "no communication",
          0xA: "under voltage", 0xB: "automatic release in progress", 0xC: "internal fault",
          0xF: "automatic release completed"}
MAJOR_FAULT = 0xA  # and above


@dataclass(frozen=True)
class Request:
    """The output registers' fields (kPa absolute for pressures, seconds for the timeout)."""

    activate: bool
    regulate: bool = False  # rGTO
    mode: int = MODE_ADVANCED
    auto_release: bool = False
    max_pressure_kpa: int = ATMOSPHERE_KPA  # rPR
    timeout_s: float = 0.0  # rSP
    min_pressure_kpa: int = ATMOSPHERE_KPA  # rFR


@dataclass(frozen=True)
class Status:
    """The input registers' fields."""

    activated: bool  # gACT
    mode: int  # gMOD
    regulating: bool  # gGTO
    sta: int  # gSTA
    obj: Obj
    vas: Vas
    fault: int  # gFLT
    requested_kpa: int  # gPR (absolute)
    pressure_kpa: int  # gPO (absolute)

    @property
    def vacuum_kpa(self) -> float:
        """Vacuum below ambient (kPa, positive while holding), 0 when the pressure is above it."""
        return float(max(ATMOSPHERE_KPA - self.pressure_kpa, 0))

    @property
    def fault_text(self) -> str:
        return f"gFLT 0x{self.fault:X} ({FAULTS.get(self.fault, 'unknown')})"


def _pack(pairs: list[tuple[int, int]]) -> list[int]:
    return [(hi & 0xFF) << 8 | (lo & 0xFF) for hi, lo in pairs]


def _unpack(registers: list[int] | tuple[int, ...]) -> bytes:
    if len(registers) != REGISTERS or any(not 0 <= r <= 0xFFFF for r in registers):
        raise ValueError(f"expected {REGISTERS} 16-bit registers, got {list(registers)!r}")
    return b"".join(r.to_bytes(2, "big") for r in registers)


def byte_kpa(value: float) -> int:
    """A pressure (kPa absolute) as a register byte, rounded and clamped to 0..255."""
    return int(min(max(round(value), 0), 255))


def encode_request(req: Request) -> list[int]:
    """The three output registers for ``req``."""
    action = int(req.activate) | (req.mode & 0b11) << 1 | int(req.regulate) << 3 | int(req.auto_release) << 4
    timeout = int(min(max(round(req.timeout_s * 10.0), 0), 255))
    return _pack([(action, 0), (0, byte_kpa(req.max_pressure_kpa)), (timeout, byte_kpa(req.min_pressure_kpa))])


def decode_request(registers: list[int] | tuple[int, ...]) -> Request:
    """The output registers as a Request (ValueError on a wrong count or value)."""
    b = _unpack(registers)
    return Request(activate=bool(b[0] & 1), regulate=bool(b[0] >> 3 & 1), mode=b[0] >> 1 & 0b11,
                   auto_release=bool(b[0] >> 4 & 1), max_pressure_kpa=b[3], timeout_s=b[4] / 10.0,
                   min_pressure_kpa=b[5])


def encode_status(st: Status) -> list[int]:
    """The three input registers for ``st``."""
    status = int(st.activated) | (st.mode & 0b11) << 1 | int(st.regulating) << 3 | (st.sta & 0b11) << 4 \
        | (int(st.obj) & 0b11) << 6
    return _pack([(status, int(st.vas) & 0b11), (st.fault & 0x0F, byte_kpa(st.requested_kpa)),
                  (byte_kpa(st.pressure_kpa), 0)])


def decode_status(registers: list[int] | tuple[int, ...]) -> Status:
    """The input registers as a Status (ValueError on a wrong count or value)."""
    b = _unpack(registers)
    return Status(activated=bool(b[0] & 1), mode=b[0] >> 1 & 0b11, regulating=bool(b[0] >> 3 & 1),
                  sta=b[0] >> 4 & 0b11, obj=Obj(b[0] >> 6 & 0b11), vas=Vas(b[1] & 0b11), fault=b[2] & 0x0F,
                  requested_kpa=b[3], pressure_kpa=b[4])
