"""Serial-port plumbing shared by the serial drivers (Kern scale, MagTouch fingertip).

pyserial is blocking, so each serial driver reads its port in a
:class:`SerialReader` -- a daemon thread that hands every chunk of bytes, with
the time it arrived on the rig clock, to the driver's parser.  The asyncio loop
never waits on the port; writes (a one-byte command) go through
``asyncio.to_thread``.

Also here:

* :func:`open_port` opens a port 8N1 and turns the operating system's refusal
  into a :class:`~squeezelab.devices.DeviceError` with a one-line hint (no such
  port, permission denied -> dialout group, port busy);
* :func:`log_drop` counts a corrupt input on a stream and logs it without
  flooding the log;
* :func:`sample_probe` is the body of a serial driver's ``probe``: connect,
  wait for a few samples, report, disconnect.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import threading
from typing import Callable

import serial

from squeezelab.clock import Clock
from squeezelab.devices import Device, DeviceError, DeviceStatus, Stream

log = logging.getLogger(__name__)

#: How long one blocking read waits before the reader checks whether it should stop.
READ_TIMEOUT_S = 0.05
#: How often the reader tries to reopen a port that vanished (USB unplugged).
REOPEN_S = 1.0


def port_hint(exc: BaseException, port: str) -> str:
    """A one-line suggestion for an error raised while opening ``port``."""
    code = getattr(exc, "errno", None)
    text = str(exc).lower()
    if code == errno.ENOENT or "no such file" in text:
        return f"no such port {port}: is the device plugged in? (ls /dev/ttyUSB* /dev/ttyACM*; set 'port' in the config)"
    if code in (errno.EACCES, errno.EPERM) or "permission denied" in text:
        return "permission denied: add the user to the dialout group (sudo usermod -aG dialout $USER), then log in again"
    if code == errno.EBUSY or "busy" in text or "exclusively lock" in text:
        return f"{port} is in use by another program (lsof {port})"
    return f"check the cable and the port name {port}"


def open_port(port: str, baud: int, *, write_timeout: float = 0.5) -> serial.Serial:
    """Open ``port`` at ``baud``, 8N1, no flow control; DeviceError (with a hint) when it cannot."""
    try:
        return serial.Serial(
            port, baudrate=baud, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE, timeout=READ_TIMEOUT_S, write_timeout=write_timeout,
            xonxoff=False, rtscts=False, exclusive=True,
        )
    except (serial.SerialException, OSError, ValueError) as e:
        code = getattr(e, "errno", None)
        why = os.strerror(code) if isinstance(code, int) else str(e)
        raise DeviceError(f"cannot open {port} ({why})", hint=port_hint(e, port)) from None


def log_drop(logger: logging.Logger, stream: Stream, reason: str, detail: str = "") -> None:
    """Count a rejected input on ``stream`` and log the first few of each reason, then every 100th."""
    stream.drop(reason)
    n = stream.drop_reasons[reason]
    if n <= 5 or n % 100 == 0:
        more = f" ({detail})" if detail else ""
        logger.warning("%s: dropped input: %s%s [%d so far]", stream.name, reason, more, n)


class SerialReader:
    """A daemon thread that reads a serial port and feeds ``on_data(chunk, t_arrival)``.

    ``on_data`` runs in the reader thread (it must only parse and publish into
    thread-safe :class:`~squeezelab.devices.Stream` objects).  An exception in it
    is logged and counted, never fatal.  When the port fails (cable pulled),
    ``up`` turns False and the thread tries to reopen it every ``REOPEN_S``
    seconds with ``reopen()``.
    """

    def __init__(
        self,
        name: str,
        port: serial.Serial,
        on_data: Callable[[bytes, float], None],
        clock: Clock,
        reopen: Callable[[], serial.Serial] | None = None,
        on_reopen: Callable[[], None] | None = None,
    ) -> None:
        self.name = name
        self.clock = clock
        self._ser: serial.Serial | None = port
        self._on_data = on_data
        self._reopen = reopen
        self._on_reopen = on_reopen
        self._stop = threading.Event()
        self._write_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=f"serial-{name}", daemon=True)
        self.up = True
        self.failures = 0          # times the port failed under us
        self.callback_errors = 0   # exceptions raised by on_data (bugs), logged
        self.bytes_read = 0

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread and close the port; safe to call twice."""
        self._stop.set()
        ser = self._ser
        if ser is not None:
            try:
                ser.cancel_read()
            except Exception:  # noqa: BLE001 - not every port type can cancel
                pass
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        self._close()

    def write(self, data: bytes) -> None:
        """Send ``data`` (blocking, bounded by the port's write timeout); DeviceError when the port is down."""
        with self._write_lock:
            ser = self._ser
            if ser is None or not self.up:
                raise DeviceError(f"{self.name}: the port is not open")
            try:
                ser.write(data)
                ser.flush()
            except (serial.SerialException, OSError) as e:
                raise DeviceError(f"{self.name}: write failed: {e}") from None

    # ------------------------------------------------------------------ thread
    def _close(self) -> None:
        with self._write_lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001
                pass

    def _run(self) -> None:
        while not self._stop.is_set():
            ser = self._ser
            if ser is None:
                if not self._try_reopen():
                    continue
                ser = self._ser
                assert ser is not None
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError) as e:
                # TypeError/AttributeError: pyserial's read on a port closed under it.
                if self._stop.is_set():
                    break
                self.up = False
                self.failures += 1
                log.warning("%s: port failed (%s); retrying every %.0f s", self.name, e, REOPEN_S)
                self._close()
                continue
            if not data:
                continue
            t = self.clock.now()
            self.bytes_read += len(data)
            try:
                self._on_data(data, t)
            except Exception:  # noqa: BLE001 - a parser bug must not kill the reader
                self.callback_errors += 1
                if self.callback_errors <= 5:
                    log.exception("%s: error while handling %d bytes", self.name, len(data))

    def _try_reopen(self) -> bool:
        if self._stop.wait(REOPEN_S) or self._reopen is None:
            return False
        try:
            ser = self._reopen()
        except DeviceError as e:
            log.debug("%s: reopen failed: %s", self.name, e)
            return False
        with self._write_lock:
            self._ser = ser
        self.up = True
        log.warning("%s: port reopened", self.name)
        if self._on_reopen is not None:
            self._on_reopen()
        return True


async def sample_probe(dev: Device, timeout: float, samples: int = 3) -> DeviceStatus:
    """Connect ``dev``, run it until ``samples`` samples arrived (or ``timeout``), report, disconnect.

    The shared body of the serial drivers' ``probe``.  A failure to connect is a
    status with ``connected = False`` and the driver's hint.
    """
    clock = dev.clock
    start = clock.now()
    try:
        await asyncio.wait_for(dev.connect(), timeout)
    except asyncio.TimeoutError:
        await dev.disconnect()
        return DeviceStatus(kind=dev.kind, driver=dev.driver, where=dev.where,
                            detail=f"no answer within {timeout:.1f} s", hint="check the cable and the port name")
    except DeviceError as e:
        await dev.disconnect()
        return DeviceStatus(kind=dev.kind, driver=dev.driver, where=dev.where, detail=str(e), hint=e.hint)
    task = clock.spawn(dev.run(), name=f"probe-{dev.kind}")
    try:
        stream = dev.streams()[0]
        n0 = stream.count
        left = max(0.0, timeout - (clock.now() - start))
        await clock.wait_until(lambda: stream.count >= n0 + samples, left, poll=0.02)
        status = dev.status()
    finally:
        task.cancel()
        try:
            await task
        except (asyncio.CancelledError, Exception):  # noqa: BLE001
            pass
        await dev.disconnect()
    status.connected = stream.count > n0
    if not status.connected:
        status.hint = status.hint or "the port opened but no valid data arrived: check the baud rate and the device's mode"
    return status
