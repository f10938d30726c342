"""CiA 402 power state machine: statusword decoding, controlword commands, the drive-side table.

Pure functions shared by the master (decode a statusword, choose the next
command towards a target state) and the drive emulator (apply a controlword).
Bit layout after CiA 402 / IEC 61800-7-201.
"""
from __future__ import annotations

from drivers.interfaces import DriveState

# controlword commands (bits 0-3 and 7)
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_DISABLE_OPERATION = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080
CW_HOMING_START = 0x0010  # bit 4 in homing mode: start homing
CW_HALT = 0x0100

# statusword bits beyond the state
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # 1 = quick stop NOT active
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_OP_SPECIFIC_12 = 1 << 12  # CSP: drive follows the target; homing: homing attained
SW_OP_SPECIFIC_13 = 1 << 13  # CSP: following error; homing: homing error

# modes of operation (0x6060 / 0x6061)
MODE_PROFILE_POSITION = 1
MODE_HOMING = 6
MODE_INTERPOLATED_POSITION = 7
MODE_CSP = 8
#: bit of each mode in 0x6502 "supported drive modes"
MODE_BIT = {1: 0, 3: 2, 4: 3, 6: 5, 7: 6, 8: 7, 9: 8, 10: 9}

_DECODE = (  # (mask, value, state), checked in order
    (0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED),
    (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DriveState.FAULT),
)

_ENCODE = {
    DriveState.NOT_READY_TO_SWITCH_ON: 0x00,
    DriveState.SWITCH_ON_DISABLED: 0x40,
    DriveState.READY_TO_SWITCH_ON: 0x21 | SW_QUICK_STOP,
    DriveState.SWITCHED_ON: 0x23 | SW_QUICK_STOP | SW_VOLTAGE_ENABLED,
    DriveState.OPERATION_ENABLED: 0x27 | SW_QUICK_STOP | SW_VOLTAGE_ENABLED,
    DriveState.QUICK_STOP_ACTIVE: 0x07 | SW_VOLTAGE_ENABLED,
    DriveState.FAULT_REACTION_ACTIVE: 0x0F | SW_VOLTAGE_ENABLED,
    DriveState.FAULT: 0x08,
}


def decode_statusword(statusword: int) -> DriveState:
    """The power state a statusword reports."""
    for mask, value, state in _DECODE:
        if statusword & mask == value:
            return state
    return DriveState.UNKNOWN


def encode_statusword(state: DriveState, extra_bits: int = 0) -> int:
    """The statusword a drive in ``state`` reports (remote bit set), plus ``extra_bits``."""
    return _ENCODE[state] | SW_REMOTE | extra_bits


def next_command(state: DriveState, target: DriveState) -> int | None:
    """The controlword that moves a drive one step from ``state`` towards ``target``.

    None when already there or when no command leads there (FAULT needs a
    fault reset first, which the caller does explicitly).
    """
    if state == target:
        return None
    if target == DriveState.OPERATION_ENABLED:
        return {
            DriveState.SWITCH_ON_DISABLED: CW_SHUTDOWN,
            DriveState.READY_TO_SWITCH_ON: CW_SWITCH_ON,
            DriveState.SWITCHED_ON: CW_ENABLE_OPERATION,
            DriveState.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE,
        }.get(state)
    if target == DriveState.SWITCH_ON_DISABLED:
        if state in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON,
                     DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE):
            return CW_DISABLE_VOLTAGE
    return None


def drive_transition(state: DriveState, controlword: int, previous_controlword: int,
                     quick_stop_option: int = 2) -> DriveState:
    """Drive side: the state after receiving ``controlword`` (CiA 402 transitions 2-12, 15, 16).

    ``quick_stop_option`` (0x605A) 5-8 keep QUICK STOP ACTIVE after the stop;
    the emulator moves from QUICK STOP ACTIVE on by itself when the axis stands still.
    """
    cw = controlword
    if state == DriveState.FAULT:
        rising_reset = (cw & CW_FAULT_RESET) and not (previous_controlword & CW_FAULT_RESET)
        return DriveState.SWITCH_ON_DISABLED if rising_reset else state  # 15
    if state in (DriveState.NOT_READY_TO_SWITCH_ON, DriveState.FAULT_REACTION_ACTIVE):
        return state  # the drive leaves these by itself
    enable_voltage = bool(cw & 0x02)
    quick_stop_off = bool(cw & 0x04)  # bit 2 = 1: no quick stop
    if not enable_voltage:
        return DriveState.SWITCH_ON_DISABLED  # 7, 9, 10, 12
    if state == DriveState.QUICK_STOP_ACTIVE:
        if quick_stop_off and quick_stop_option >= 5 and cw & 0x0F == CW_ENABLE_OPERATION:
            return DriveState.OPERATION_ENABLED  # 16
        return state
    if not quick_stop_off:
        if state == DriveState.OPERATION_ENABLED:
            return DriveState.QUICK_STOP_ACTIVE  # 11
        return DriveState.SWITCH_ON_DISABLED  # 7, 10
    low = cw & 0x0F
    if state == DriveState.SWITCH_ON_DISABLED:
        return DriveState.READY_TO_SWITCH_ON if low & 0x07 == CW_SHUTDOWN else state  # 2
    if state == DriveState.READY_TO_SWITCH_ON:
        if low == CW_SWITCH_ON:
            return DriveState.SWITCHED_ON  # 3
        if low == CW_ENABLE_OPERATION:
            return DriveState.OPERATION_ENABLED  # 3 + 4 (allowed by CiA 402)
        return state
    if state == DriveState.SWITCHED_ON:
        if low == CW_ENABLE_OPERATION:
            return DriveState.OPERATION_ENABLED  # 4
        if low & 0x07 == CW_SHUTDOWN:
            return DriveState.READY_TO_SWITCH_ON  # 6
        return state
    if state == DriveState.OPERATION_ENABLED:
        if low == CW_DISABLE_OPERATION:
            return DriveState.SWITCHED_ON  # 5
        if low & 0x07 == CW_SHUTDOWN:
            return DriveState.READY_TO_SWITCH_ON  # 8
        return state
    return state


def supports_mode(supported_drive_modes: int, mode: int) -> bool:
    """Whether the 0x6502 bit field lists ``mode``."""
    bit = MODE_BIT.get(mode)
    return bit is not None and bool(supported_drive_modes >> bit & 1)
