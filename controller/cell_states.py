"""The cell's state machine: states, events and the transition table.

``TRANSITIONS`` is the single source of truth: every state change of the
controller goes through ``next_state`` (via ``StateMachine.fire``), which
refuses any (state, event) pair not in the table with a ``StateError`` naming
the state and the event. docs/state_machine.md is drawn from this table
(``python3 -m controller.cell_states --doc``).

Guards derived from the table's states:
- ``MOTION_STATES``: the only states in which setpoints may reach the axes
  (EXECUTE and its sub-states GRIP/RELEASE hold the robot still while the
  chuck acts, JOG, HOMING for drives that home by moving).
- FAULT and ESTOP are latched: the only way out is the operator's ``reset``.
"""
from __future__ import annotations

import enum
import threading
import time
from dataclasses import dataclass

from controller.errors import UserError


class StateError(UserError):
    """A command that the cell's current state does not allow (HTTP 409; CLI exit 2)."""


class CellState(str, enum.Enum):
    DISABLED = "DISABLED"  # drives disabled, nothing moves
    HOMING = "HOMING"  # enabling and homing the axes
    IDLE = "IDLE"  # enabled and homed, holding position
    JOG = "JOG"  # an operator jog (step or hold-to-run) is moving the robot
    CAPTURE = "CAPTURE"  # grabbing a camera frame
    ACQUIRE = "ACQUIRE"  # recognising the parts and their poses
    PLAN = "PLAN"  # planning the collision-free pick-and-place (or a goto move)
    EXECUTE = "EXECUTE"  # streaming the trajectory to the axes
    GRIP = "GRIP"  # EXECUTE sub-state: robot still at the pick, chuck gripping
    RELEASE = "RELEASE"  # EXECUTE sub-state: robot still at the place, chuck releasing
    VERIFY = "VERIFY"  # capturing again and checking that A lies on B
    PAUSED = "PAUSED"  # motion decelerated along the path and held; resume continues it
    FAULT = "FAULT"  # latched fault; axes quick-stopped; only reset clears it
    ESTOP = "ESTOP"  # latched emergency stop; only reset clears it


class Event(str, enum.Enum):
    POWER_ON = "power_on"
    POWER_OFF = "power_off"
    HOMED = "homed"
    START = "start"  # begin an assembly cycle
    GOTO = "goto"  # plan a point-to-point move (operator goto)
    JOG = "jog"
    JOG_DONE = "jog_done"
    CAPTURED = "captured"
    ACQUIRED = "acquired"
    PLANNED = "planned"
    GRIP = "grip"
    GRIPPED = "gripped"
    RELEASE = "release"
    RELEASED = "released"
    EXECUTED = "executed"  # cycle trajectory done -> verify
    ARRIVED = "arrived"  # goto trajectory done -> idle
    NEXT_STEP = "next_step"  # verified; capture for the next step
    DONE = "done"  # verified; no more steps/cycles (or a stop was requested)
    ABORT = "abort"  # a step that cannot proceed and moved nothing (part not found, no plan)
    STOP = "stop"  # operator stop while nothing moves (before EXECUTE or while PAUSED)
    PAUSE = "pause"
    RESUME = "resume"
    FAULT = "fault"
    ESTOP = "estop"
    RESET = "reset"


S, E = CellState, Event

#: States in which setpoints may be streamed to the axes.
MOTION_STATES = frozenset({S.EXECUTE, S.JOG, S.HOMING})
#: Latched states: only RESET leaves them.
LATCHED_STATES = frozenset({S.FAULT, S.ESTOP})
#: States of a running cycle or move (the worker thread is busy).
BUSY_STATES = frozenset({S.HOMING, S.JOG, S.CAPTURE, S.ACQUIRE, S.PLAN, S.EXECUTE, S.GRIP,
                         S.RELEASE, S.VERIFY, S.PAUSED})

_table: dict[tuple[CellState, Event], CellState] = {
    (S.DISABLED, E.POWER_ON): S.HOMING,
    (S.HOMING, E.HOMED): S.IDLE,
    (S.IDLE, E.POWER_OFF): S.DISABLED,
    (S.IDLE, E.START): S.CAPTURE,
    (S.IDLE, E.GOTO): S.PLAN,
    (S.IDLE, E.JOG): S.JOG,
    (S.JOG, E.JOG_DONE): S.IDLE,
    (S.CAPTURE, E.CAPTURED): S.ACQUIRE,
    (S.ACQUIRE, E.ACQUIRED): S.PLAN,
    (S.PLAN, E.PLANNED): S.EXECUTE,
    (S.EXECUTE, E.GRIP): S.GRIP,
    (S.GRIP, E.GRIPPED): S.EXECUTE,
    (S.EXECUTE, E.RELEASE): S.RELEASE,
    (S.RELEASE, E.RELEASED): S.EXECUTE,
    (S.EXECUTE, E.EXECUTED): S.VERIFY,
    (S.EXECUTE, E.ARRIVED): S.IDLE,
    (S.VERIFY, E.NEXT_STEP): S.CAPTURE,
    (S.VERIFY, E.DONE): S.IDLE,
    (S.EXECUTE, E.PAUSE): S.PAUSED,
    (S.PAUSED, E.RESUME): S.EXECUTE,
    (S.PAUSED, E.STOP): S.IDLE,
}
for _s in (S.CAPTURE, S.ACQUIRE, S.PLAN, S.VERIFY):
    _table[(_s, E.ABORT)] = S.IDLE
    _table[(_s, E.STOP)] = S.IDLE
for _s in CellState:
    if _s not in LATCHED_STATES:
        _table[(_s, E.FAULT)] = S.FAULT
    _table[(_s, E.ESTOP)] = S.ESTOP
_table[(S.FAULT, E.RESET)] = S.DISABLED
_table[(S.ESTOP, E.RESET)] = S.DISABLED

#: (state, event) -> next state. Anything absent is refused.
TRANSITIONS: dict[tuple[CellState, Event], CellState] = dict(_table)
del _table, _s


def allowed_events(state: CellState) -> list[Event]:
    """The events the table accepts in ``state``, in declaration order."""
    return [e for e in Event if (state, e) in TRANSITIONS]


def next_state(state: CellState, event: Event) -> CellState:
    """The state ``event`` leads to from ``state``; StateError naming both when refused."""
    try:
        return TRANSITIONS[(state, event)]
    except KeyError:
        if state in LATCHED_STATES:
            hint = f"; the {state.value} latch is cleared only by reset"
        else:
            ok = ", ".join(e.value for e in allowed_events(state))
            hint = f"; allowed in {state.value}: {ok}"
        raise StateError(f"'{event.value}' is not allowed in state {state.value}{hint}") from None


@dataclass(frozen=True)
class Transition:
    """One recorded state change (``at`` is time.time(), seconds since the epoch)."""

    source: CellState
    event: Event
    target: CellState
    at: float


class StateMachine:
    """Thread-safe current state; ``fire`` is the one place that changes it."""

    def __init__(self, initial: CellState = CellState.DISABLED, listener=None) -> None:
        self._state = initial
        self._lock = threading.RLock()
        self._listener = listener  # called with each Transition, under the lock
        self.changed = threading.Condition(self._lock)

    @property
    def state(self) -> CellState:
        return self._state

    @property
    def lock(self) -> threading.RLock:
        """Hold it to check-and-act on the state atomically."""
        return self._lock

    def fire(self, event: Event, expect: CellState | frozenset | None = None) -> Transition:
        """Apply ``event``; StateError when the table (or ``expect``, if given) refuses it."""
        with self._lock:
            source = self._state
            if expect is not None:
                wanted = expect if isinstance(expect, frozenset) else frozenset({expect})
                if source not in wanted:
                    raise StateError(f"'{event.value}' is not allowed in state {source.value}")
            target = next_state(source, event)
            self._state = target
            tr = Transition(source, event, target, time.time())
            if self._listener is not None:
                self._listener(tr)
            self.changed.notify_all()
            return tr

    def wait_for(self, states: frozenset, timeout_s: float) -> bool:
        """Block until the state is one of ``states`` (True) or the timeout (False)."""
        with self._lock:
            return self.changed.wait_for(lambda: self._state in states, timeout_s)


def mermaid() -> str:
    """The transition table as a Mermaid state diagram (FAULT/ESTOP edges from every state folded)."""
    lines = ["stateDiagram-v2", "    [*] --> DISABLED"]
    for (src, ev), dst in TRANSITIONS.items():
        if ev in (E.FAULT, E.ESTOP):
            continue
        lines.append(f"    {src.value} --> {dst.value}: {ev.value}")
    faulting = sorted(s.value for s in CellState if (s, E.FAULT) in TRANSITIONS)
    lines.append(f"    note right of FAULT: fault from {', '.join(faulting)}")
    lines.append("    note right of ESTOP: estop from every state")
    lines.append("    ANY --> FAULT: fault")
    lines.append("    ANY --> ESTOP: estop")
    return "\n".join(lines)


def draw_png(path) -> None:
    """Draw the table as a PNG (matplotlib, circular layout; fault/estop edges in red)."""
    import math

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = [S.DISABLED, S.HOMING, S.IDLE, S.JOG, S.CAPTURE, S.ACQUIRE, S.PLAN, S.EXECUTE,
             S.GRIP, S.RELEASE, S.VERIFY, S.PAUSED]
    pos = {s: (math.cos(2 * math.pi * i / len(order) + math.pi / 2) * 4,
               math.sin(2 * math.pi * i / len(order) + math.pi / 2) * 4) for i, s in enumerate(order)}
    pos[S.FAULT] = (-7.5, -3.5)
    pos[S.ESTOP] = (7.5, -3.5)
    fig, ax = plt.subplots(figsize=(13, 10))
    for (src, ev), dst in TRANSITIONS.items():
        faulty = ev in (E.FAULT, E.ESTOP)
        (x0, y0), (x1, y1) = pos[src], pos[dst]
        ax.annotate("", xy=(x1, y1), xytext=(x0, y0),
                    arrowprops=dict(arrowstyle="-|>", color="tab:red" if faulty else "tab:blue",
                                    alpha=0.12 if faulty else 0.8, shrinkA=22, shrinkB=22,
                                    connectionstyle="arc3,rad=0.12"))
        if not faulty:
            ax.text(x0 * 0.45 + x1 * 0.55, y0 * 0.45 + y1 * 0.55, ev.value, fontsize=7,
                    color="tab:blue", ha="center")
    for s, (x, y) in pos.items():
        colour = "mistyrose" if s in LATCHED_STATES else "honeydew" if s in MOTION_STATES else "white"
        ax.text(x, y, s.value, ha="center", va="center", fontsize=10, fontweight="bold",
                bbox=dict(boxstyle="round,pad=0.5", fc=colour, ec="black"))
    ax.set_xlim(-9, 9)
    ax.set_ylim(-6, 5.5)
    ax.set_axis_off()
    ax.set_title("deltacell cell state machine (from controller.cell_states.TRANSITIONS)\n"
                 "green: motion allowed; red: latched (reset only); faint red: fault/estop edges")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def markdown_table() -> str:
    """Every allowed transition as a Markdown table."""
    rows = ["| state | event | next state |", "|---|---|---|"]
    rows += [f"| {s.value} | {e.value} | {d.value} |" for (s, e), d in TRANSITIONS.items()]
    return "\n".join(rows)


if __name__ == "__main__":  # regenerate the diagram: python3 -m controller.cell_states --doc
    import sys
    from pathlib import Path

    if "--doc" in sys.argv:
        docs = Path(__file__).resolve().parent.parent / "docs"
        draw_png(docs / "state_machine.png")
        print(mermaid())
    else:
        print(markdown_table())
