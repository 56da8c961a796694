"""A fake MagTouch fingertip (its Arduino) on a pseudo-terminal.

It streams frames as the firmware does: ``0xAA`` + 4 taxels x (x, y, z), each
value a 16-bit count sent big-endian and bitwise-NOT, at ``rate_hz``.

The counts come from a callback, ``counts() -> 12 integers`` (taxel-major
X0, Y0, Z0, X1, ...).  They are the sensor's *true* counts and may leave the
16-bit range: the fake wraps them modulo 2**16 as the MLX90393 does, so a test
exercises the driver's overflow correction.  ``max_step`` limits how far a
count moves per frame (a field changes continuously; the driver treats a jump
of 2**11 counts between frames as corruption).  :func:`counts_for_field`
turns fields in microtesla into counts; :meth:`inject` sends raw bytes
(corruption) before the next frame.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np

from .pty import PtyPair

LSB_XY_UT = 0.150
LSB_Z_UT = 0.242
LSB = np.tile([LSB_XY_UT, LSB_XY_UT, LSB_Z_UT], 4)


def encode_frame(counts: np.ndarray) -> bytes:
    """One frame: 0xAA + 12 big-endian bitwise-NOT uint16 values (counts wrapped modulo 2**16)."""
    c = np.asarray(counts, dtype=np.int64) % 65536
    return b"\xaa" + (~c & 0xFFFF).astype(">u2").tobytes()


def counts_for_field(field_ut: np.ndarray) -> np.ndarray:
    """Fields (12,) in uT -> the nearest whole counts."""
    return np.rint(np.asarray(field_ut, dtype=np.float64).reshape(12) / LSB).astype(np.int64)


class FakeFingertip:
    def __init__(
        self,
        *,
        rate_hz: float = 100.0,
        counts: Callable[[], np.ndarray] | None = None,
        max_step: int | None = 1000,
    ) -> None:
        self.rate_hz = rate_hz
        self.counts = counts or (lambda: np.zeros(12, np.int64))
        self.max_step = max_step
        #: The true counts of every frame sent (int64, unwrapped).
        self.sent: list[np.ndarray] = []
        self._current: np.ndarray | None = None
        self._pending: list[bytes] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._pty = PtyPair()
        self.port = self._pty.port
        self._thread = threading.Thread(target=self._run, name="fake-magtouch", daemon=True)

    def start(self) -> "FakeFingertip":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._pty.close()

    def __enter__(self) -> "FakeFingertip":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def inject(self, data: bytes) -> None:
        """Send ``data`` as is before the next frame."""
        with self._lock:
            self._pending.append(bytes(data))

    def _next_counts(self) -> np.ndarray:
        target = np.asarray(self.counts(), dtype=np.int64).reshape(12)
        if self._current is None or self.max_step is None:
            self._current = target.copy()
        else:
            self._current = self._current + np.clip(target - self._current, -self.max_step, self.max_step)
        return self._current.copy()

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            self._pty.read(0.0)           # the firmware ignores input; keep the pty drained
            with self._lock:
                pending, self._pending = self._pending, []
            for chunk in pending:
                self._pty.write(chunk)
            c = self._next_counts()
            self._pty.write(encode_frame(c))
            self.sent.append(c)
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))
