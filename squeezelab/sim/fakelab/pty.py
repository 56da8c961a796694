"""A pseudo-terminal pair standing in for a USB-serial port."""

from __future__ import annotations

import os
import select
import tty


class PtyPair:
    """``port`` is the path a driver opens; the fake side reads and writes ``master``.

    The slave end stays open here too, so that reading the master never fails
    with EIO while the driver has the port closed.
    """

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.closed = False

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def read(self, timeout: float) -> bytes:
        """Whatever the driver wrote, waiting up to ``timeout`` s (b"" if nothing)."""
        r, _, _ = select.select([self.master], [], [], max(0.0, timeout))
        if not r:
            return b""
        try:
            return os.read(self.master, 4096)
        except OSError:
            return b""

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
