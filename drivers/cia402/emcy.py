"""EMCY messages as text (CiA 301 classes refined by common CiA 402 codes)."""
from __future__ import annotations

from canopen.emcy import EmcyError

#: frequent CiA 402 / CiA 301 emergency codes
CODES = {
    0x2310: "continuous over-current",
    0x2320: "short circuit at outputs",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "device temperature too high",
    0x4310: "drive temperature too high",
    0x5530: "EEPROM fault",
    0x6100: "internal software error",
    0x7121: "motor blocked",
    0x7305: "incremental sensor 1 fault",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard error or heartbeat error",
    0x8140: "recovered from bus off",
    0x8250: "RPDO timeout",
    0x8400: "velocity speed controller fault",
    0x8611: "following error",
    0xFF00: "device specific",
}


def describe_emcy(code: int) -> str:
    """A short text for an EMCY error code."""
    text = CODES.get(code)
    if text is None:
        text = EmcyError(code, 0, b"", 0.0).get_desc() or "unknown"
    return f"0x{code:04X} {text}"
