"""The Gello arm's trigger: one Dynamixel servo (XL330-M288-T), protocol 2.0, dynamixel-sdk.

The trigger is a servo used as an angle sensor.  A reader thread polls its
Present Position (control-table address 132, 4 bytes, signed, 4096 counts per
turn) at ``poll_hz`` (>= 100 Hz) and publishes, with the arrival time on the
rig clock,

* ``value``: the squeeze ``g = clip((deg - open_deg) / (closed_deg - open_deg), 0, 1)``
  (0 = released, 1 = fully squeezed; gello_software's gripper mapping), and
* ``angle``: the raw angle in degrees (what ``squeezelab calibrate-trigger`` measures).

dynamixel-sdk is synchronous and spins while it waits for a status packet, so
it lives in that thread; the event loop only reads the latest sample.  A read
that fails -- no status packet (``COMM_RX_TIMEOUT``), a corrupt one
(``COMM_RX_CORRUPT``, bad CRC) or an error byte from the servo -- is counted
per reason on the stream, logged once per outage, and followed by a short
back-off; the thread never dies of it.  A servo that stops answering simply
leaves the latest sample ageing: the trigger becomes stale and ``status()``
says so.

:class:`DynamixelReader` is the synchronous part, shared with the calibration
command.  Tests drive all of this through the real SDK against a fake
protocol-2.0 bus on a pty pair (``tests/fakes/fake_dynamixel.py``).
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import threading
from collections import Counter

from dynamixel_sdk import COMM_RX_CORRUPT, COMM_RX_TIMEOUT, COMM_SUCCESS, PacketHandler, PortHandler

from squeezelab.clock import Clock
from squeezelab.devices import DeviceError, DeviceStatus, Stream, Trigger
from squeezelab.drivers.gello_trigger_config import GelloTriggerConfig

log = logging.getLogger(__name__)

PROTOCOL = 2.0
ADDR_PRESENT_POSITION = 132
COUNTS_PER_REV = 4096
#: Longest single wait of a serial read for a status packet's bytes (the SDK loops until its packet timeout).
READ_WAIT_S = 0.002
MODELS = {1200: "XL330-M288-T", 1190: "XL330-M077-T", 1060: "XL430-W250-T", 1020: "XM430-W350"}

#: Error numbers of the low 7 bits of a status packet's error byte (protocol 2.0).
STATUS_ERRORS = {
    1: "result fail",
    2: "instruction error",
    3: "CRC error (the servo got a corrupt packet)",
    4: "data range error",
    5: "data length error",
    6: "data limit error",
    7: "access error",
}
HARDWARE_ALERT = 0x80


def counts_to_deg(counts: int) -> float:
    return counts * 360.0 / COUNTS_PER_REV


def squeeze(deg: float, open_deg: float, closed_deg: float) -> float:
    """0 = released, 1 = fully squeezed (clipped)."""
    g = (deg - open_deg) / (closed_deg - open_deg)
    return min(1.0, max(0.0, g))


def port_problem(port: str) -> tuple[str, str] | None:
    """(message, hint) when a serial device cannot be opened; None when it looks fine."""
    if not os.path.exists(port):
        return (f"no such port {port}", "is the Gello's U2D2 plugged in? (`ls /dev/ttyUSB*`)")
    if not os.access(port, os.R_OK | os.W_OK):
        return (f"permission denied on {port}",
                "add yourself to the dialout group: `sudo usermod -aG dialout $USER`, then log in again")
    return None


class DynamixelReader:
    """One servo's Present Position, read synchronously with dynamixel-sdk."""

    def __init__(self, port: str, baud: int, servo_id: int) -> None:
        self.port_name = port
        self.baud = baud
        self.servo_id = servo_id
        self.port: PortHandler | None = None
        self.packets = PacketHandler(PROTOCOL)
        self.model = 0

    def open(self, tries: int = 3) -> int:
        """Open the port and PING the servo; returns its model number.  DeviceError with a hint otherwise."""
        problem = port_problem(self.port_name)
        if problem is not None:
            raise DeviceError(*problem)
        port = PortHandler(self.port_name)
        try:
            port.openPort()
        except Exception as e:  # noqa: BLE001 - pyserial raises several kinds
            raise DeviceError(f"cannot open {self.port_name}: {e}",
                              "is another program (Dynamixel Wizard, a Gello script) holding the port?") from None
        if not port.setBaudRate(self.baud):
            port.closePort()
            raise DeviceError(f"baud rate {self.baud} is not supported by dynamixel-sdk")
        # dynamixel-sdk opens the port non-blocking (timeout 0) and polls it in a loop until the status
        # packet is in: a busy wait, a quarter of a core at 200 reads/s (measured in the fake lab).  A
        # short blocking read waits in the kernel instead; the SDK's own packet timeout still bounds it.
        port.ser.timeout = READ_WAIT_S
        self.port = port
        result = COMM_RX_TIMEOUT
        for _ in range(tries):
            model, result, error = self.packets.ping(port, self.servo_id)
            if result == COMM_SUCCESS:
                self.model = model
                return model
        self.close()
        raise DeviceError(
            f"no answer from Dynamixel id {self.servo_id} at {self.baud} baud ({self.packets.getTxRxResult(result)})",
            "check the servo's power and cable, its id and baud rate (Dynamixel Wizard); the Gello uses 57600",
        )

    def read_counts(self) -> tuple[int | None, str | None, int]:
        """(signed Present Position or None, failure reason or None, status error byte)."""
        assert self.port is not None, "not open"
        raw, result, error = self.packets.read4ByteTxRx(self.port, self.servo_id, ADDR_PRESENT_POSITION)
        if result != COMM_SUCCESS:
            reason = {COMM_RX_TIMEOUT: "no answer", COMM_RX_CORRUPT: "corrupt packet"}.get(result, "comm failure")
            return None, reason, 0
        if error & 0x7F:
            return None, f"servo error: {STATUS_ERRORS.get(error & 0x7F, hex(error & 0x7F))}", error
        counts = raw - (1 << 32) if raw >= (1 << 31) else raw
        return counts, None, error

    def close(self) -> None:
        if self.port is not None:
            try:
                self.port.closePort()
            except Exception:  # noqa: BLE001 - closing must not fail the caller
                pass
            self.port = None


class GelloTrigger(Trigger):
    """The trigger behind the :class:`~squeezelab.devices.Trigger` interface."""

    driver = "gello"

    def __init__(self, cfg: GelloTriggerConfig, clock: Clock) -> None:
        super().__init__(clock, cfg.stale_after_s)
        self.cfg = cfg
        self.angle: Stream[float] = Stream("trigger_angle")
        self.reader = DynamixelReader(cfg.port, cfg.baud, cfg.servo_id)
        self.errors: Counter[str] = Counter()
        self.hardware_alert = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._fails_in_row = 0
        self._read_time_s = 0.0

    @property
    def where(self) -> str:
        return f"{self.cfg.port} id {self.cfg.servo_id} ({self.cfg.baud} baud)"

    async def connect(self) -> None:
        model = await asyncio.to_thread(self.reader.open)
        log.info("Gello trigger: %s on %s", MODELS.get(model, f"model {model}"), self.where)
        self._stop.clear()
        self._thread = threading.Thread(target=self._read_loop, name="gello-trigger", daemon=True)
        self._thread.start()
        self.connected = True

    async def disconnect(self) -> None:
        self.connected = False
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None:
            await asyncio.to_thread(t.join, 2.0)
        self.reader.close()

    # -- the reader thread --------------------------------------------------------

    def _read_loop(self) -> None:
        period = 1.0 / self.cfg.poll_hz
        next_t = self.clock.now()
        while not self._stop.is_set():
            t0 = self.clock.now()
            try:
                counts, failure, error = self.reader.read_counts()
            except Exception as e:  # noqa: BLE001 - a reader thread must outlive odd SDK errors
                counts, failure, error = None, f"{type(e).__name__}", 0
            t = self.clock.now()
            self._read_time_s = t - t0
            if counts is None:
                self._failed(failure or "comm failure")
                self._stop.wait(self.cfg.retry_backoff_s)
                next_t = self.clock.now()
                continue
            if self._fails_in_row >= 3:
                log.warning("Gello trigger answers again after %d failed reads", self._fails_in_row)
            self._fails_in_row = 0
            if error & HARDWARE_ALERT and not self.hardware_alert:
                self.hardware_alert = True
                log.warning("Gello trigger servo reports a hardware alert (see its Hardware Error Status)")
            deg = counts_to_deg(counts)
            self.angle.publish(deg, t)
            self.value.publish(squeeze(deg, self.cfg.open_deg, self.cfg.closed_deg), t)
            next_t += period
            delay = next_t - self.clock.now()
            if delay < -period:
                next_t = self.clock.now()       # fell behind: do not burst to catch up
            elif delay > 0:
                self._stop.wait(delay)

    def _failed(self, reason: str) -> None:
        self.errors[reason] += 1
        self.value.drop(reason)
        self._fails_in_row += 1
        if self._fails_in_row == 3:
            log.warning("Gello trigger on %s: %s (3 reads in a row)", self.cfg.port, reason)

    # -- status ---------------------------------------------------------------------------

    def status(self) -> DeviceStatus:
        st = super().status()
        st.latency_s = self._read_time_s or None
        parts = [MODELS.get(self.reader.model, f"model {self.reader.model}")] if self.reader.model else []
        if self.connected and not self.is_fresh():
            parts.append("stale")
        if self.errors:
            parts.append(", ".join(f"{n} x {r}" for r, n in self.errors.most_common()))
        if self.hardware_alert:
            parts.append("hardware alert")
        st.detail = "; ".join(parts)
        return st



async def probe(c: GelloTriggerConfig, clock: Clock, timeout: float) -> DeviceStatus:
    """PING the servo and time a few reads, within ``timeout``; never raises."""
    st = DeviceStatus(kind="trigger", driver="gello")
    st.where = f"{c.port} id {c.servo_id} ({c.baud} baud)"
    reader = DynamixelReader(c.port, c.baud, c.servo_id)
    done = threading.Event()

    def attempt() -> None:
        # Runs in a worker thread; it closes its own port, also when the caller gave up waiting.
        try:
            model = reader.open()
            st.connected = True
            t0 = clock.wall()
            n = ok = 0
            last = 0
            while n < 20 and clock.wall() - t0 < min(0.3, timeout / 2) and not done.is_set():
                counts, _, _ = reader.read_counts()
                n += 1
                if counts is not None:
                    ok += 1
                    last = counts
            dt = clock.wall() - t0
            st.rate_hz = ok / dt if dt > 0 else 0.0
            st.latency_s = dt / n if n else None
            st.detail = MODELS.get(model, f"model {model}")
            if ok:
                st.detail += f", {counts_to_deg(last):.1f} deg"
            if ok < n:
                st.detail += f"; {n - ok} of {n} reads failed"
        finally:
            reader.close()

    try:
        await asyncio.wait_for(asyncio.to_thread(attempt), timeout)
    except asyncio.TimeoutError:
        st.hint = f"no answer within {timeout:.1f} s"
    except DeviceError as e:
        st.connected = False
        st.detail = str(e)
        st.hint = e.hint or str(e)
    except Exception as e:  # noqa: BLE001 - a probe reports, it does not crash `squeezelab devices`
        st.detail = f"{type(e).__name__}: {e}"
        st.hint = "unexpected error while probing the trigger"
    finally:
        done.set()
    if not math.isfinite(st.rate_hz):
        st.rate_hz = 0.0
    return st
