"""Switchable faults of the simulated devices: on for the next N uses, or until cleared."""
from __future__ import annotations

from typing import Generic, Hashable, TypeVar

F = TypeVar("F", bound=Hashable)


class FaultSwitches(Generic[F]):
    """Which faults are on and for how many more uses (None: until cleared). Not locked: the owner's lock guards it."""

    def __init__(self) -> None:
        self._on: dict[F, int | None] = {}

    def switch_on(self, fault: F, count: int | None = None) -> None:
        self._on[fault] = count

    def clear(self, fault: F | None = None) -> None:
        if fault is None:
            self._on.clear()
        else:
            self._on.pop(fault, None)

    def take(self, fault: F) -> bool:
        """True when ``fault`` applies to this use (consumes one of its count)."""
        if fault not in self._on:
            return False
        n = self._on[fault]
        if n is not None:
            if n <= 1:
                del self._on[fault]
            else:
                self._on[fault] = n - 1
        return True

    def __contains__(self, fault: F) -> bool:
        return fault in self._on
