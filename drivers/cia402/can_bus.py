"""Opening the python-can bus a CanConfig names (virtual, udp_multicast on loopback, socketcan)."""
from __future__ import annotations

import can

from drivers.interfaces import DriverConfigError


def open_can_bus(interface: str, channel: str, bitrate: int, udp_port: int | None = None) -> can.BusABC:
    """A python-can bus; DriverConfigError naming interface and channel when it cannot be opened."""
    kwargs: dict = {"interface": interface, "channel": channel}
    if interface == "udp_multicast":  # needs msgpack; without it can.Bus raises CanInterfaceNotImplementedError
        kwargs.update(port=udp_port or 43113, hop_limit=0)  # hop limit 0: never leaves this host
    elif interface == "socketcan":
        pass  # the bitrate of a socketcan link is set with `ip link`, not here
    elif interface == "virtual":
        kwargs.update(receive_own_messages=False)
    else:
        kwargs.update(bitrate=bitrate)
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise DriverConfigError(f"can.interface {interface!r} channel {channel!r}: cannot open the bus: "
                                f"{str(exc) or type(exc).__name__}") from None
