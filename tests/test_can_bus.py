"""drivers.cia402.can_bus: opening the bus a config names."""
import os
import random
import socket

import pytest

from drivers.cia402.can_bus import UDP_RECEIVE_BUFFER_BYTES, open_can_bus
from drivers.interfaces import DriverConfigError


def _rcvbuf(fd: int) -> int:
    sock = socket.socket(fileno=os.dup(fd))
    try:
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    finally:
        sock.close()


def test_a_udp_multicast_bus_gets_a_receive_buffer_that_holds_a_stall_of_traffic():
    # the kernel default (~208 KiB) dropped SYNCs, setpoints and SDO replies under load
    with open("/proc/sys/net/core/rmem_max") as f:
        rmem_max = int(f.read())
    bus = open_can_bus("udp_multicast", f"239.74.{random.randrange(256)}.{random.randrange(1, 255)}",
                       1_000_000, 40000 + random.randrange(5000))
    try:
        expected = UDP_RECEIVE_BUFFER_BYTES if os.geteuid() == 0 else min(UDP_RECEIVE_BUFFER_BYTES, rmem_max)
        assert _rcvbuf(bus.fileno()) >= expected  # the kernel reports twice what it grants
    finally:
        bus.shutdown()


def test_an_unknown_interface_is_refused_naming_it():
    with pytest.raises(DriverConfigError, match="'nosuchcan'.*channel 'x'"):
        open_can_bus("nosuchcan", "x", 1_000_000)
