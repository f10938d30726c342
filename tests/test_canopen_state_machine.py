"""CiA 402 state machine: statusword decoding and the drive-side transition table."""
import pytest

from drivers.cia402 import state_machine as sm
from drivers.interfaces import DriveState as S

REAL_STATES = [s for s in S if s != S.UNKNOWN]


@pytest.mark.parametrize("state", REAL_STATES)
def test_encoded_statusword_decodes_to_the_same_state(state):
    assert sm.decode_statusword(sm.encode_statusword(state)) == state
    # operation-mode bits and warnings do not change the state
    assert sm.decode_statusword(sm.encode_statusword(state, sm.SW_OP_SPECIFIC_12 | sm.SW_WARNING)) == state


@pytest.mark.parametrize("word, state", [
    (0x0250, S.SWITCH_ON_DISABLED), (0x0231, S.READY_TO_SWITCH_ON), (0x0233, S.SWITCHED_ON),
    (0x1237, S.OPERATION_ENABLED), (0x0217, S.QUICK_STOP_ACTIVE), (0x021F, S.FAULT_REACTION_ACTIVE),
    (0x0218, S.FAULT), (0x0000, S.NOT_READY_TO_SWITCH_ON)])
def test_vendor_style_statuswords(word, state):
    assert sm.decode_statusword(word) == state


TRANSITIONS = [  # (number, from, controlword, to)
    (2, S.SWITCH_ON_DISABLED, sm.CW_SHUTDOWN, S.READY_TO_SWITCH_ON),
    (3, S.READY_TO_SWITCH_ON, sm.CW_SWITCH_ON, S.SWITCHED_ON),
    (4, S.SWITCHED_ON, sm.CW_ENABLE_OPERATION, S.OPERATION_ENABLED),
    (5, S.OPERATION_ENABLED, sm.CW_DISABLE_OPERATION, S.SWITCHED_ON),
    (6, S.SWITCHED_ON, sm.CW_SHUTDOWN, S.READY_TO_SWITCH_ON),
    (7, S.READY_TO_SWITCH_ON, sm.CW_DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    (7, S.READY_TO_SWITCH_ON, sm.CW_QUICK_STOP, S.SWITCH_ON_DISABLED),
    (8, S.OPERATION_ENABLED, sm.CW_SHUTDOWN, S.READY_TO_SWITCH_ON),
    (9, S.OPERATION_ENABLED, sm.CW_DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    (10, S.SWITCHED_ON, sm.CW_DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    (11, S.OPERATION_ENABLED, sm.CW_QUICK_STOP, S.QUICK_STOP_ACTIVE),
    (12, S.QUICK_STOP_ACTIVE, sm.CW_DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
]


@pytest.mark.parametrize("number, start, controlword, end", TRANSITIONS)
def test_drive_transition_table(number, start, controlword, end):
    assert sm.drive_transition(start, controlword, 0) == end


def test_fault_reset_needs_a_rising_edge():
    assert sm.drive_transition(S.FAULT, sm.CW_FAULT_RESET, 0) == S.SWITCH_ON_DISABLED  # 15
    assert sm.drive_transition(S.FAULT, sm.CW_FAULT_RESET, sm.CW_FAULT_RESET) == S.FAULT
    assert sm.drive_transition(S.FAULT, sm.CW_ENABLE_OPERATION, 0) == S.FAULT


def test_quick_stop_active_returns_to_enabled_only_with_options_5_to_8():
    assert sm.drive_transition(S.QUICK_STOP_ACTIVE, sm.CW_ENABLE_OPERATION, sm.CW_QUICK_STOP, 6) == S.OPERATION_ENABLED
    assert sm.drive_transition(S.QUICK_STOP_ACTIVE, sm.CW_ENABLE_OPERATION, sm.CW_QUICK_STOP, 2) == S.QUICK_STOP_ACTIVE


def test_next_command_walks_up_and_down():
    state, seen = S.SWITCH_ON_DISABLED, []
    while (cw := sm.next_command(state, S.OPERATION_ENABLED)) is not None:
        state = sm.drive_transition(state, cw, 0)
        seen.append(state)
    assert seen == [S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED]
    assert sm.next_command(S.FAULT, S.OPERATION_ENABLED) is None
    assert sm.drive_transition(S.OPERATION_ENABLED, sm.next_command(S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED), 0) \
        == S.SWITCH_ON_DISABLED


def test_supported_modes_bits():
    assert sm.supports_mode(0x0185, sm.MODE_CSP) and not sm.supports_mode(0x0185, sm.MODE_HOMING)
    assert sm.supports_mode(0x001F0065, sm.MODE_HOMING) and not sm.supports_mode(0x001F0065, sm.MODE_CSP)
