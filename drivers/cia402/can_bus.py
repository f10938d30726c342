"""Opening the python-can bus a CanConfig names (virtual, udp_multicast on loopback, socketcan)."""
from __future__ import annotations

import os
import socket

import can

from drivers.interfaces import DriverConfigError

#: receive buffer of a udp_multicast bus (bytes). A real CAN controller never drops a frame
#: that was acknowledged, but a UDP socket drops datagrams silently once its buffer is full:
#: with the default 208 KiB, a receiver held off a core for some tens of ms lost SYNCs,
#: setpoints, TPDOs and SDO replies (RcvbufErrors in /proc/net/snmp), which showed as spurious
#: following errors and "No SDO response received" under load.
UDP_RECEIVE_BUFFER_BYTES = 4 << 20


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
        bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
        raise DriverConfigError(f"can.interface {interface!r} channel {channel!r}: cannot open the bus: "
                                f"{str(exc) or type(exc).__name__}") from None
    if interface == "udp_multicast":
        enlarge_receive_buffer(bus.fileno(), UDP_RECEIVE_BUFFER_BYTES)
    return bus


def enlarge_receive_buffer(fd: int, size: int) -> int:
    """Set the receive buffer of socket ``fd`` to ``size`` bytes (SO_RCVBUFFORCE where permitted,
    else SO_RCVBUF, which the kernel caps at net.core.rmem_max); returns the size the kernel
    reports (twice the usable bytes, see socket(7))."""
    sock = socket.socket(fileno=os.dup(fd))  # a duplicate: closing it leaves the bus's socket open
    try:
        try:
            sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), size)
        except OSError:  # no CAP_NET_ADMIN
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    finally:
        sock.close()
