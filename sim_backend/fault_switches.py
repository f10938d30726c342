"""Switchable faults of the simulated devices: on for the next N uses (optionally after M uses
that pass unharmed), or until cleared."""
from __future__ import annotations

from typing import Generic, Hashable, TypeVar

F = TypeVar("F", bound=Hashable)


class FaultSwitches(Generic[F]):
    """Which faults are on and for how many more uses (None: until cleared). Not locked: the owner's lock guards it."""

    def __init__(self) -> None:
        self._on: dict[F, int | None] = {}
        self._after: dict[F, int] = {}  # uses left that pass unharmed before the fault applies

    def switch_on(self, fault: F, count: int | None = None, after: int = 0) -> None:
        """``fault`` on for ``count`` uses (None: until cleared), beginning ``after`` uses from now."""
        self._on[fault] = count
        if after > 0:
            self._after[fault] = int(after)
        else:
            self._after.pop(fault, None)

    def clear(self, fault: F | None = None) -> None:
        if fault is None:
            self._on.clear()
            self._after.clear()
        else:
            self._on.pop(fault, None)
            self._after.pop(fault, None)

    def take(self, fault: F) -> bool:
        """True when ``fault`` applies to this use (consumes one of its count, or of its delay)."""
        if fault not in self._on:
            return False
        if fault in self._after:
            self._after[fault] -= 1
            if self._after[fault] <= 0:
                del self._after[fault]
            return False
        n = self._on[fault]
        if n is not None:
            if n <= 1:
                del self._on[fault]
            else:
                self._on[fault] = n - 1
        return True

    def __contains__(self, fault: F) -> bool:
        """``fault`` is on and no longer delayed (does not consume a use)."""
        return fault in self._on and fault not in self._after
