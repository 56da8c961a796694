"""The suite's own guard: no test reaches an address off this machine (tests/netguard.py)."""

from __future__ import annotations

import asyncio
import socket

import pytest

from netguard import OffMachineConnection


@pytest.mark.parametrize("host", ["10.255.255.1", "192.168.1.10", "8.8.8.8", "example.org"])
def test_a_connection_off_the_machine_fails_naming_the_address(host: str) -> None:
    with pytest.raises(OffMachineConnection, match=host.replace(".", r"\.")):
        socket.create_connection((host, 30004), timeout=0.5)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with pytest.raises(OffMachineConnection, match="not a loopback address"):
            s.sendto(b"x", (host, 9))
        with pytest.raises(OffMachineConnection):
            s.connect_ex((host, 9))
    finally:
        s.close()


async def test_asyncio_connections_are_guarded_too() -> None:
    with pytest.raises(OffMachineConnection, match="192.168.1.10"):
        await asyncio.open_connection("192.168.1.10", 30004)


def test_loopback_passes() -> None:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    try:
        c = socket.create_connection(srv.getsockname(), timeout=1.0)
        c.close()
    finally:
        srv.close()
