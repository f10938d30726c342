"""drivers.lifecycle.LatchedLifecycle: the state machine every device shares (camera, chucks)."""
from __future__ import annotations

import pytest

from drivers.interfaces import DriverConfigError, DriverError, LifecycleState
from drivers.lifecycle import LatchedLifecycle


class Device(LatchedLifecycle):
    """A device whose opening fails while ``broken`` is set; records its calls."""

    name = "test device"

    def __init__(self) -> None:
        super().__init__()
        self.broken: str | None = None
        self.calls: list[str] = []

    def _open(self) -> None:
        self.calls.append("open")
        if self.broken:
            raise DriverError(self.broken)

    def _close(self) -> None:
        self.calls.append("close")

    def _on_activate(self) -> None:
        self.calls.append("activate")

    def _on_recover(self) -> None:
        self.calls.append("recovered")

    def act(self) -> None:
        with self._lock:
            self._require_ready("act")


def test_lifecycle_walks_unconfigured_inactive_active_and_back():
    dev = Device()
    assert dev.lifecycle_state is LifecycleState.UNCONFIGURED
    with pytest.raises(DriverError, match="test device: cannot act in state unconfigured"):
        dev.act()
    dev.configure()
    dev.configure()  # a second configure does not reopen
    assert dev.calls == ["open"] and dev.lifecycle_state is LifecycleState.INACTIVE
    dev.activate()
    dev.act()
    dev.deactivate()
    assert dev.lifecycle_state is LifecycleState.INACTIVE
    dev.shutdown()
    dev.shutdown()
    assert dev.lifecycle_state is LifecycleState.FINALIZED and dev.calls[-2:] == ["close", "close"]


def test_failed_open_is_a_config_error_and_closes_what_it_opened():
    dev = Device()
    dev.broken = "no such port"
    with pytest.raises(DriverConfigError, match="no such port"):
        dev.configure()
    assert dev.calls == ["open", "close"]
    assert dev.lifecycle_state is LifecycleState.UNCONFIGURED


def test_latched_fault_refuses_commands_until_recover_reopens():
    dev = Device()
    dev.configure()
    dev.activate()
    err = dev._latch("port gone")
    assert str(err) == "test device: port gone"
    assert dev.error() == "port gone" and dev.lifecycle_state is LifecycleState.ERROR
    with pytest.raises(DriverError, match=r"fault latched \(port gone\); recover\(\) first"):
        dev.act()
    with pytest.raises(DriverError, match="not possible in state error"):
        dev.activate()
    dev.broken = "still gone"
    with pytest.raises(DriverError, match="still gone") as exc:
        dev.recover()
    assert not isinstance(exc.value, DriverConfigError)  # a runtime fault now
    assert dev.error() == "port gone"
    dev.broken = None
    dev.calls.clear()
    dev.recover()
    assert dev.calls == ["close", "open", "recovered"]
    assert dev.error() is None and dev.lifecycle_state is LifecycleState.INACTIVE
    dev.activate()
    dev.act()


def test_recover_without_a_fault_does_not_reopen_and_needs_configure():
    dev = Device()
    with pytest.raises(DriverError, match="not configured"):
        dev.recover()
    dev.configure()
    dev.activate()
    dev.calls.clear()
    dev.recover()
    assert dev.calls == ["recovered"] and dev.lifecycle_state is LifecycleState.INACTIVE
