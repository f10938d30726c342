"""The lifecycle bookkeeping devices share: the state, the latched fault and the open/close hooks.

A device implements ``_open`` (open and check it; DriverError, or
DriverConfigError, when it cannot be used: nothing moves) and ``_close``, and
may add a check before ACTIVE (``_on_activate``) and reset its own state after
a successful recover (``_on_recover``). ``_latch(cause)`` latches a fault
(lifecycle ERROR) and returns the DriverError to raise; ``recover()`` reopens
the device and clears it, and fails while the cause persists.
"""
from __future__ import annotations

import abc
import threading

from drivers.interfaces import DriverConfigError, DriverError, Lifecycle, LifecycleState


class LatchedLifecycle(Lifecycle):
    """configure/activate/deactivate/shutdown/error/recover over ``_open``/``_close``, with a fault latch."""

    #: names the device in messages, e.g. "chuck /dev/ttyUSB0"
    name: str = "device"

    def __init__(self) -> None:
        self._state = LifecycleState.UNCONFIGURED
        self._fault: str | None = None
        self._lock = threading.RLock()

    @abc.abstractmethod
    def _open(self) -> None:
        """Open and check the device (lock held); DriverError when it cannot be used."""

    def _close(self) -> None:
        """Release the device (lock held; default: nothing to release). Must not raise."""

    def _on_activate(self) -> None:
        """A check before ACTIVE (lock held; default: none); DriverError refuses the activation."""

    def _on_recover(self) -> None:
        """Forget per-connection state after a successful recover (lock held; default: nothing)."""

    @property
    def lifecycle_state(self) -> LifecycleState:
        return self._state

    def configure(self) -> None:
        """Open and check the device; DriverConfigError when it cannot be used (nothing moves)."""
        with self._lock:
            if self._state not in (LifecycleState.UNCONFIGURED, LifecycleState.FINALIZED):
                return
            self._fault = None
            try:
                self._open()
            except DriverError as exc:
                self._close()
                self._state = LifecycleState.UNCONFIGURED
                if isinstance(exc, DriverConfigError):
                    raise
                raise DriverConfigError(str(exc)) from None
            self._state = LifecycleState.INACTIVE

    def activate(self) -> None:
        with self._lock:
            if self._state not in (LifecycleState.INACTIVE, LifecycleState.ACTIVE):
                raise DriverError(f"{self.name}: not possible in state {self._state.value}")
            self._on_activate()
            self._state = LifecycleState.ACTIVE

    def deactivate(self) -> None:
        with self._lock:
            if self._state is LifecycleState.ACTIVE:
                self._state = LifecycleState.INACTIVE

    def shutdown(self) -> None:
        with self._lock:
            self._close()
            self._state = LifecycleState.FINALIZED

    def error(self) -> str | None:
        return self._fault

    def recover(self) -> None:
        """Reopen the device and clear the latched fault (back to INACTIVE); DriverError while it
        still cannot be opened. Without a latched fault it only returns to INACTIVE."""
        with self._lock:
            if self._state in (LifecycleState.UNCONFIGURED, LifecycleState.FINALIZED):
                raise DriverError(f"{self.name}: not configured")
            if self._fault is not None:
                self._close()
                try:
                    self._open()
                except DriverError as exc:
                    self._close()
                    raise DriverError(str(exc)) from None  # a runtime fault now, not a configuration error
            self._fault = None
            self._on_recover()
            self._state = LifecycleState.INACTIVE

    # ------------------------------------------------------------ for the device's commands
    def _latch(self, cause: str) -> DriverError:
        """Latch ``cause`` (lifecycle ERROR once configured); the DriverError to raise."""
        self._fault = cause
        if self._state is not LifecycleState.UNCONFIGURED:
            self._state = LifecycleState.ERROR
        return DriverError(f"{self.name}: {cause}")

    def _require(self, *states: LifecycleState, what: str = "") -> None:
        """The device is in one of ``states``, or DriverError (``what``: the refused action, for the message)."""
        if self._state not in states:
            refused = f"cannot {what}" if what else "not possible"
            raise DriverError(f"{self.name}: {refused} in state {self._state.value}")

    def _require_ready(self, what: str = "") -> None:
        """No fault latched and ACTIVE, or DriverError (nothing is sent to the device)."""
        if self._fault is not None:
            raise DriverError(f"{self.name}: fault latched ({self._fault}); recover() first")
        self._require(LifecycleState.ACTIVE, what=what)
