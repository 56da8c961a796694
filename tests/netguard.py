"""A guard that keeps the test suite on this machine.

Installed for the whole pytest process by ``conftest.py``: any ``connect``,
``connect_ex`` or ``sendto`` to an address outside the loopback range raises
:class:`OffMachineConnection` naming the address -- before a packet is sent.
Unix-domain sockets (D-Bus, tmux) are local by nature and pass.

Child processes (the UR3 driver's ur_rtde process) are not covered by this
Python-level guard; ``scripts/test`` therefore also runs the suite in a network
namespace that has only a loopback interface, where such a connection cannot
leave the machine either.
"""

from __future__ import annotations

import ipaddress
import socket
from typing import Any

_original: dict[str, Any] = {}


class OffMachineConnection(AssertionError):
    """A test tried to reach an address that is not this machine's loopback."""


def _is_loopback(host: str) -> bool:
    host = host.split("%", 1)[0]            # IPv6 scope id
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    # A name: only the loopback names pass; any other is refused without being looked up.
    if host.lower() in ("localhost", "localhost.localdomain", "ip6-localhost"):
        return True
    return False


def _is_ip_literal(host: str) -> bool:
    """An address written out (resolving it asks nobody; connecting to it is checked on its own)."""
    try:
        ipaddress.ip_address(host.split("%", 1)[0])
        return True
    except ValueError:
        return False


def check(address: Any) -> None:
    """Raise unless ``address`` (a socket address) stays on this machine."""
    if isinstance(address, (str, bytes)):   # AF_UNIX path or abstract name
        return
    if isinstance(address, tuple) and address and isinstance(address[0], str):
        if not _is_loopback(address[0]):
            raise OffMachineConnection(f"a test tried to contact {address[0]!r} (port {address[1] if len(address) > 1 else '?'}),"
                                       " which is not a loopback address: tests stay on this machine")
        return
    # Bluetooth or other families: not IP traffic
    return


def install() -> None:
    if _original:
        return
    cls = socket.socket
    _original.update(connect=cls.connect, connect_ex=cls.connect_ex, sendto=cls.sendto,
                     getaddrinfo=socket.getaddrinfo)

    def getaddrinfo(host: Any, *args: Any, **kw: Any) -> Any:
        # Looking a name up may itself ask a DNS server off the machine.
        if isinstance(host, bytes):
            host = host.decode()
        if isinstance(host, str) and host and not _is_ip_literal(host) and not _is_loopback(host):
            raise OffMachineConnection(f"a test tried to look up or contact {host!r}, which is not a loopback address:"
                                       " tests stay on this machine")
        return _original["getaddrinfo"](host, *args, **kw)

    def connect(self: socket.socket, address: Any) -> Any:
        if self.family in (socket.AF_INET, socket.AF_INET6):
            check(address)
        return _original["connect"](self, address)

    def connect_ex(self: socket.socket, address: Any) -> Any:
        if self.family in (socket.AF_INET, socket.AF_INET6):
            check(address)
        return _original["connect_ex"](self, address)

    def sendto(self: socket.socket, data: Any, *args: Any) -> Any:
        if self.family in (socket.AF_INET, socket.AF_INET6) and args:
            check(args[-1])
        return _original["sendto"](self, data, *args)

    cls.connect = connect            # type: ignore[method-assign]
    cls.connect_ex = connect_ex      # type: ignore[method-assign]
    cls.sendto = sendto              # type: ignore[method-assign]
    socket.getaddrinfo = getaddrinfo  # type: ignore[assignment]


def uninstall() -> None:
    if not _original:
        return
    socket.getaddrinfo = _original.pop("getaddrinfo")
    for name, fn in _original.items():
        setattr(socket.socket, name, fn)
    _original.clear()
