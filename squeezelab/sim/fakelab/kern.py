"""A fake Kern PCB scale on a pseudo-terminal, speaking the scale's RS-232 protocol.

What it does, as the KERN manual (PCB-BA-e) describes the scale:

* ``mode="continuous"`` (menu ``AU PC``): one 18-character line per reading at ``rate_hz``;
* ``mode="polled"``: silent until it receives ``w`` (any weight) or ``s`` (stable weight),
  then answers with one line;
* ``t`` tares (the next readings are relative to the weight at that moment); no reply;
* a line is ``M``/blank, sign, 10-character value, blank, 3-character unit
  (blank while unstable), CR LF; an error is 11 blanks + ``Error`` + CR LF.

The gross weight comes from the ``weight()`` callback (grams) and stability
from ``stable()``; a test can plug in the simulated world's pan weight.
Faults to order: :meth:`inject` raw bytes (garbage), :meth:`error` lines,
``split=True`` writes every line in two pieces with a pause between,
:meth:`unplug`/:meth:`replug` a cable (the port path is a symlink that moves
to a new pty).
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable, Literal

from .pty import PtyPair


def kern_line(grams: float, stable: bool = True, *, unit: str = "g", mark: str = " ", decimals: int = 1) -> bytes:
    """One 18-byte line as the scale sends it."""
    sign = "-" if grams < 0 else " "
    value = f"{abs(grams):.{decimals}f}".rjust(10)
    unit_field = f"{unit:<3}" if stable else "   "
    line = f"{mark}{sign}{value} {unit_field}\r\n"
    assert len(line) == 18, line
    return line.encode("ascii")


ERROR_LINE = b" " * 11 + b"Error\r\n"


class FakeKernScale:
    def __init__(
        self,
        *,
        mode: Literal["continuous", "polled"] = "continuous",
        rate_hz: float = 10.0,
        weight: Callable[[], float] = lambda: 0.0,
        stable: Callable[[], bool] | None = None,
        decimals: int = 1,
        split: bool = False,
        unit: str = "g",
    ) -> None:
        self.mode = mode
        self.rate_hz = rate_hz
        self.weight = weight
        self.stable = stable or (lambda: True)
        self.decimals = decimals
        self.split = split
        self.unit = unit
        self.zero = 0.0
        #: Every byte received from the driver, in order.
        self.received = bytearray()
        #: (grams shown, stable) of every reading line sent.
        self.sent: list[tuple[float, bool]] = []
        self.errors_sent = 0
        self._pending: list[bytes] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._dir = Path(tempfile.mkdtemp(prefix="fake-kern-"))
        self.port = str(self._dir / "ttyKERN")
        self._pty: PtyPair | None = None

    # ------------------------------------------------------------------ control
    def start(self) -> "FakeKernScale":
        self._pty = PtyPair()
        tmp = self.port + ".new"
        os.symlink(self._pty.port, tmp)
        os.replace(tmp, self.port)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="fake-kern", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._pty is not None:
            self._pty.close()
            self._pty = None

    def unplug(self) -> None:
        """The cable comes out: the pty disappears."""
        self.stop()

    def replug(self) -> None:
        """The cable goes back in: a new pty behind the same port path."""
        self.start()

    def __enter__(self) -> "FakeKernScale":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
        try:
            os.unlink(self.port)
            self._dir.rmdir()
        except OSError:
            pass

    def inject(self, data: bytes) -> None:
        """Send ``data`` as is, before the next line."""
        with self._lock:
            self._pending.append(bytes(data))

    def error(self, n: int = 1) -> None:
        """Send ``n`` Error lines before the next reading."""
        with self._lock:
            self._pending.extend([ERROR_LINE] * n)
            self.errors_sent += n

    @property
    def tares(self) -> int:
        return self.received.count(b"t")

    @property
    def polls(self) -> int:
        return self.received.count(b"w")

    # ------------------------------------------------------------------ the scale
    def _run(self) -> None:
        pty = self._pty
        assert pty is not None
        period = 1.0 / self.rate_hz
        next_t = time.monotonic() + period
        while not self._stop.is_set():
            wait = max(0.0, next_t - time.monotonic()) if self.mode == "continuous" else 0.02
            data = pty.read(min(wait, 0.05))
            for b in data:
                self._command(bytes([b]))
            if self.mode == "continuous" and time.monotonic() >= next_t:
                self._emit()
                next_t += period
            elif self.mode == "polled" and self._pending:
                self._flush_pending()

    def _command(self, c: bytes) -> None:
        self.received += c
        if c == b"t":
            self.zero = self.weight()
        elif c in (b"w", b"s") and self.mode == "polled":
            self._emit()

    def _flush_pending(self) -> None:
        assert self._pty is not None
        with self._lock:
            pending, self._pending = self._pending, []
        for chunk in pending:
            self._pty.write(chunk)

    def _emit(self) -> None:
        pty = self._pty
        assert pty is not None
        self._flush_pending()
        stable = bool(self.stable())
        shown = round(self.weight() - self.zero, self.decimals)
        line = kern_line(shown, stable, unit=self.unit, decimals=self.decimals)
        if self.split:
            cut = 7
            pty.write(line[:cut])
            time.sleep(0.01)
            pty.write(line[cut:])
        else:
            pty.write(line)
        self.sent.append((shown, stable))
