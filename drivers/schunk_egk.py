"""Schunk EGK 40 gripper over Modbus RTU (pymodbus 3.16, asyncio client).

(Over 400 lines on purpose: the BKS register map, the keep-alive and the fault handling are one
wire protocol, kept whole.)

The EGK is a SCHUNK "BKS" module.  Its parameters are Modbus holding registers
at ``instance - 1`` (bkstools' convention), and every value travels as its
*little-endian bytes in big-endian registers*: the float 12.5 mm is the two
registers ``[0x0000, 0x4841]``, the command code MOVE_POS (0xB0) is the single
register ``0xB000``.  :func:`encode`/:func:`decode` do that packing.

Positions are jaw travel in mm with 0 = open; the rig thinks in opening width,
so ``width = max_pos - actual_pos`` and ``set_pos = max_pos - width``, with
``min_pos``/``max_pos`` read from the module at connect (the stroke of a given
unit is not taken on faith).

Timing.  The module drops communication unless it is addressed about every
50 ms, so a background task (:meth:`SchunkEGK.run`) owns the bus: it polls
``actual_pos`` (and ``err_code``) every ``keepalive_s`` (40 ms by default),
publishes the width stream from those polls, and sends the latest commanded
move as soon as the control loop asks for it.  :meth:`SchunkEGK.command` only
stores the target and wakes that task, so the 15 Hz loop never waits for the
bus; a newer target supersedes one not yet sent.  Every request is bounded by
pymodbus' answer timeout (``timeout_s``, with ``retries``) and by an outer
``asyncio.wait_for``.

Errors.  ``err_code`` is decoded with :data:`ERROR_CODES` (unknown codes are
shown in hex).  Move errors (blocked, aborted, "not feasible") are
re-acknowledged before the next move, at most ``max_reacks`` times within
``reack_window_s``; any other error -- or too many re-ACKs -- faults the
gripper: :meth:`command` then raises :class:`DeviceError` until the operator
clears it with :meth:`acknowledge`.  A module that stops answering is not an
exception in the loop: failed polls are counted, the width stream goes stale
and ``status()`` says why.

``port`` may be a serial device or any pyserial URL (``socket://HOST:PORT``
for an RS-485-to-Ethernet gateway); the tests use the latter against a
pymodbus server that holds the BKS register map (``tests/fakes/fake_bks.py``).
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import struct
from collections import deque
from typing import Any

from pymodbus.client import AsyncModbusSerialClient
from pymodbus.exceptions import ModbusException
from pymodbus.framer import FramerType

from squeezelab.clock import Clock
from squeezelab.devices import DeviceError, DeviceStatus, Gripper
from squeezelab.drivers.schunk_egk_config import SchunkConfig

log = logging.getLogger(__name__)

# pymodbus logs every unanswered request at ERROR level; the driver reports
# outages itself (once, and in status()), so keep pymodbus quiet unless the
# user configured its logger.
if logging.getLogger("pymodbus").level == logging.NOTSET:
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

# ---------------------------------------------------------------------------
# The BKS parameter map (instances; the register address is instance - 1)
# ---------------------------------------------------------------------------

COMMAND_CODE = 0x0100   # UINT16
ERR_CODE = 0x0118       # enum, 1 byte
WRN_CODE = 0x0120       # enum, 1 byte
SET_POS = 0x0200        # float, mm
SET_VEL = 0x0208        # float, mm/s
ACTUAL_POS = 0x0230     # float, mm
MODULE_TYPE = 0x0500    # enum, 1 byte
MIN_POS = 0x0600        # float, mm
MAX_POS = 0x0608        # float, mm
MAX_VEL = 0x0630        # float, mm/s

CMD_ACK = 0x8B
CMD_FAST_STOP = 0x90
CMD_STOP = 0x91
CMD_MOVE_POS = 0xB0

MODULE_TYPES = {15: "EGK_40_N_B", 18: "EGK_40_M_B", 14: "EGK_25_N_B", 17: "EGK_25_M_B", 16: "EGK_50_N_B", 19: "EGK_50_M_B"}

#: BKS firmware error codes (SCHUNK bkstools ``eErrorCode``), with what they mean here.
ERROR_CODES: dict[int, str] = {
    0x00: "no error",
    0x03: "ERR_NO_RIGHTS: insufficient access rights for the request",
    0x04: "INF_UNKNOWN_CMD: unknown command code",
    0x05: "INF_FAILED: command failed",
    0x12: "INF_WRONG_TYPE: wrong data type",
    0x14: "INF_NO_AUTHORITY: the module is controlled from another channel",
    0x1B: "INF_VAL_LIM_MAX: value above its maximum",
    0x1C: "INF_VAL_LIM_MIN: value below its minimum",
    0x28: "ERR_BT_FAILED: boot failed",
    0x6C: "ERR_MOT_TEMP_LO: motor temperature too low",
    0x6D: "ERR_MOT_TEMP_HI: motor temperature too high",
    0x70: "ERR_LGC_TEMP_LO: logic temperature too low",
    0x71: "ERR_LGC_TEMP_HI: logic temperature too high",
    0x72: "ERR_LGC_VOLT_LO: logic supply voltage too low",
    0x73: "ERR_LGC_VOLT_HI: logic supply voltage too high",
    0x74: "ERR_MOT_VOLT_LO: motor supply voltage too low",
    0x75: "ERR_MOT_VOLT_HI: motor supply voltage too high",
    0x7C: "ERR_REBOOT: the module rebooted",
    0x7E: "ERR_POWER_STAGE: power stage fault",
    0x89: "ERR_ZV_NOT_FOUND: zero vector not found",
    0x8A: "ERR_ENC_PHASE: encoder phase error",
    0x8B: "ERR_ENC_SIN_LO: encoder sine signal too low",
    0x8C: "ERR_ENC_SIN_HI: encoder sine signal too high",
    0x8D: "ERR_ENC_COS_LO: encoder cosine signal too low",
    0x8E: "ERR_ENC_COS_HI: encoder cosine signal too high",
    0x8F: "ERR_ENC_SHORTCUT: encoder short circuit",
    0x90: "WRN_LGC_TEMP_LO: logic temperature low",
    0x91: "WRN_LGC_TEMP_HI: logic temperature high",
    0x92: "WRN_MOT_TEMP_LO: motor temperature low",
    0x93: "WRN_MOT_TEMP_HI: motor temperature high",
    0x94: "WRN_NOT_FEASIBLE: the command is not feasible",
    0x96: "WRN_LGC_VOLT_LO: logic supply voltage low",
    0x97: "WRN_LGC_VOLT_HI: logic supply voltage high",
    0x98: "WRN_MOT_VOLT_LO: motor supply voltage low",
    0x99: "WRN_MOT_VOLT_HI: motor supply voltage high",
    0x9B: "WRN_FLASH_FAILED: flash write failed",
    0x9C: "WRN_ERASE_FAILED: flash erase failed",
    0x9D: "WRN_FACT_FAILED: factory reset failed",
    0x9E: "WRN_AUTH_FAILED: authentication failed",
    0x9F: "WRN_SD_NOT_PREP: SD card not prepared",
    0xA1: "WRN_NO_PART: no workpiece gripped",
    0xB4: "ERR_ENC_PULSES: encoder pulse error",
    0xB5: "ERR_ENC_NO_INDEX: encoder index not found",
    0xB6: "ERR_ENC_MN_INDEX: encoder index error",
    0xB7: "ERR_ENC_HALL_ILL: illegal Hall sensor state",
    0xB8: "ERR_ENC_NO_HALL: no Hall sensor signal",
    0xBA: "ERR_CHP_TIMEOUT: brake chopper timeout",
    0xBB: "ERR_CHP_FAILED: brake chopper failed",
    0xD4: "ERR_INVAL_PHRASE: invalid command phrase",
    0xD5: "ERR_SOFT_LOW: below the lower software limit",
    0xD6: "ERR_SOFT_HIGH: above the upper software limit",
    0xD9: "ERR_FAST_STOP: fast stop (needs an ACK)",
    0xDE: "ERR_CURRENT: over-current",
    0xDF: "ERR_I2T: I2t limit reached (motor overloaded)",
    0xE1: "ERR_INTERNAL: internal error",
    0xE4: "ERR_TOO_FAST: moving too fast",
    0xE7: "ERR_FLASH_FAILED: flash failed",
    0xEF: "ERR_COMM_LOST: communication lost (no request within the keep-alive time)",
    0xF0: "ERR_REF_ABORT_TO: referencing aborted (timeout)",
    0xF1: "ERR_MOV_ABORT_TO: move aborted (timeout)",
    0xF2: "ERR_NO_REF: not referenced",
    0xF4: "ERR_MOVE_BLOCKED: move blocked (something between the jaws?)",
    0xF5: "ERR_UNKNOWN_HW: unknown hardware",
    0xF6: "ERR_BLOCK_FAILED: blocking failed",
    0xF7: "ERR_NO_COMM: no communication",
    0xF8: "ERR_WRONG_HW: wrong hardware",
    0xF9: "ERR_WRONG_MODULE: wrong module type",
    0xFA: "ERR_SD_FAILED: SD card failed",
    0xFB: "ERR_FLASH_LOST: flash contents lost",
    0xFC: "ERR_SW_COMM: internal software communication error",
}

#: Errors of a single move that an ACK clears and the next move may retry.
MOVE_ERRORS = frozenset({0x05, 0x1B, 0x1C, 0x94, 0xA1, 0xEF, 0xF1, 0xF4})
#: Failed polls in a row after which the link counts as down.
LINK_DOWN_AFTER = 3


def describe_error(code: int) -> str:
    """One line for an ``err_code`` value; unknown codes in hex."""
    text = ERROR_CODES.get(code)
    return f"0x{code:02X} {text}" if text else f"unknown error code 0x{code:02X}"


# ---------------------------------------------------------------------------
# Register packing: little-endian bytes in big-endian registers
# ---------------------------------------------------------------------------


def encode(fmt: str, value: Any) -> list[int]:
    """Registers for ``value`` packed with the struct code ``fmt`` ("f", "H", "B", ...)."""
    data = struct.pack("<" + fmt, value)
    if len(data) % 2:
        data += b"\x00"
    return list(struct.unpack(f">{len(data) // 2}H", data))


def decode(fmt: str, registers: list[int]) -> Any:
    """The value of struct code ``fmt`` held in ``registers`` (the inverse of :func:`encode`)."""
    data = struct.pack(f">{len(registers)}H", *registers)
    return struct.unpack("<" + fmt, data[: struct.calcsize("<" + fmt)])[0]


def _nregs(fmt: str) -> int:
    return (struct.calcsize("<" + fmt) + 1) // 2


def port_problem(port: str) -> tuple[str, str] | None:
    """(message, hint) when a serial device path cannot be opened; None for URLs or when fine."""
    if "://" in port:
        return None
    if not os.path.exists(port):
        return (f"no such port {port}",
                "is the USB-RS485 adapter plugged in? (`ls /dev/ttyUSB*`; CH340 adapters: `sudo apt remove brltty`)")
    if not os.access(port, os.R_OK | os.W_OK):
        return (f"permission denied on {port}",
                "add yourself to the dialout group: `sudo usermod -aG dialout $USER`, then log in again")
    return None


class BusError(Exception):
    """One Modbus request got no valid answer (timeout, bad CRC, exception response)."""


# ---------------------------------------------------------------------------
# The driver
# ---------------------------------------------------------------------------


class SchunkEGK(Gripper):
    """The EGK 40 behind the :class:`~squeezelab.devices.Gripper` interface (width in mm)."""

    driver = "schunk"

    def __init__(self, cfg: SchunkConfig, clock: Clock) -> None:
        super().__init__(clock, cfg.stale_after_s)
        self.cfg = cfg
        self.client: AsyncModbusSerialClient | None = None
        self.min_pos = 0.0
        self.max_pos = 0.0
        self.max_vel = math.inf
        self.module = ""
        self._bus = asyncio.Lock()
        self._wake = asyncio.Event()
        self._target: tuple[float, float] | None = None     # (width, speed) not yet sent
        self._last_vel: float | None = None                  # set_vel as last written
        #: the module's current err_code (0 = none), as last read
        self.err_code = 0
        #: a fault the operator must clear (acknowledge()); commands raise meanwhile
        self.fault: str | None = None
        self._reack_times: deque[float] = deque()
        self.reacks = 0
        self.comm_errors = 0
        self._fails_in_row = 0
        self.link_up = False
        self.moves_sent = 0
        self._latency: deque[float] = deque(maxlen=32)

    @property
    def where(self) -> str:
        c = self.cfg
        return f"{c.port} slave {c.slave} ({c.baud} 8{c.parity}{c.stopbits})"

    # -- one request ------------------------------------------------------------

    async def _request(self, what: str, call: Any) -> Any:
        """Run one pymodbus request under the bus lock, bounded in time; BusError on any failure."""
        assert self.client is not None, "not connected"
        bound = self.cfg.timeout_s * (self.cfg.retries + 1) + 0.5
        async with self._bus:
            t0 = self.clock.wall()
            try:
                rr = await asyncio.wait_for(call(), bound)
            except asyncio.TimeoutError:
                raise BusError(f"{what}: no answer within {bound:.2f} s") from None
            except ModbusException as e:
                raise BusError(f"{what}: {e}") from None
            if rr.isError():
                raise BusError(f"{what}: exception response {getattr(rr, 'exception_code', '?')}")
            self._latency.append(self.clock.wall() - t0)
            return rr

    async def _read(self, instance: int, fmt: str) -> Any:
        c = self.client
        assert c is not None
        rr = await self._request(
            f"read 0x{instance:04X}",
            lambda: c.read_holding_registers(instance - 1, count=_nregs(fmt), device_id=self.cfg.slave),
        )
        return decode(fmt, list(rr.registers))

    async def _write(self, instance: int, fmt: str, value: Any) -> None:
        c = self.client
        assert c is not None
        regs = encode(fmt, value)
        if len(regs) == 1:
            call = lambda: c.write_register(instance - 1, regs[0], device_id=self.cfg.slave)  # noqa: E731
        else:
            call = lambda: c.write_registers(instance - 1, regs, device_id=self.cfg.slave)  # noqa: E731
        await self._request(f"write 0x{instance:04X}", call)

    async def _send_command(self, code: int) -> None:
        await self._write(COMMAND_CODE, "H", code)

    # -- lifecycle ------------------------------------------------------------------

    async def connect(self) -> None:
        c = self.cfg
        problem = port_problem(c.port)
        if problem is not None:
            raise DeviceError(problem[0], problem[1])
        self.client = AsyncModbusSerialClient(
            c.port, framer=FramerType.RTU, baudrate=c.baud, bytesize=8, parity=c.parity,
            stopbits=c.stopbits, timeout=c.timeout_s, retries=c.retries, reconnect_delay=0.2,
            reconnect_delay_max=2.0,
        )
        try:
            ok = await asyncio.wait_for(self.client.connect(), c.connect_timeout_s)
        except asyncio.TimeoutError:
            ok = False
        if not ok:
            self.client.close()
            self.client = None
            raise DeviceError(f"cannot open {c.port}", "check the port name and that no other program holds it")
        try:
            self.min_pos = float(await self._read(MIN_POS, "f"))
            self.max_pos = float(await self._read(MAX_POS, "f"))
            self.max_vel = float(await self._read(MAX_VEL, "f"))
        except BusError as e:
            await self.disconnect()
            raise DeviceError(
                f"no answer from slave {c.slave} ({e})",
                f"check power, A/B wiring, slave id (lab units: 11 or 12), baud {c.baud} and parity {c.parity} "
                "(8E1 per bkstools; some setups use 8N1)",
            ) from None
        if not (math.isfinite(self.min_pos) and math.isfinite(self.max_pos) and self.max_pos > self.min_pos):
            await self.disconnect()
            raise DeviceError(f"implausible stroke min_pos={self.min_pos} max_pos={self.max_pos} mm")
        if not (math.isfinite(self.max_vel) and self.max_vel > 0):
            self.max_vel = math.inf
        try:
            t = int(await self._read(MODULE_TYPE, "B"))
            self.module = MODULE_TYPES.get(t, f"module type {t}")
        except BusError:
            self.module = "unknown module type"
        self.min_width = 0.0
        self.max_width = self.max_pos - self.min_pos
        # Acknowledge whatever the module reports from before we came.
        await self._send_command(CMD_ACK)
        code = int(await self._read(ERR_CODE, "B"))
        if code != 0:
            await self.disconnect()
            raise DeviceError(f"the gripper reports {describe_error(code)} and an ACK does not clear it",
                              "check the module's LED; power-cycle it if the error persists")
        await self._poll()
        self.connected = True
        log.info("Schunk %s on %s: stroke %.1f..%.1f mm", self.module, self.where, self.min_pos, self.max_pos)

    async def disconnect(self) -> None:
        self.connected = False
        self.link_up = False
        if self.client is not None:
            self.client.close()
            self.client = None

    async def run(self) -> None:
        """Own the bus: send new targets at once, poll every ``keepalive_s`` (the keep-alive)."""
        period = self.cfg.keepalive_s
        next_poll = self.clock.now()
        while True:
            try:
                if self._target is not None:
                    target, self._target = self._target, None
                    try:
                        await self._move(*target)
                    except BusError as e:
                        self._comm_failed(e)
                now = self.clock.now()
                if now >= next_poll:
                    await self._poll()
                    next_poll = max(next_poll + period, self.clock.now() - period / 2)
                    continue
                if self._target is None:
                    await self._wait_for_work(next_poll)
            except asyncio.CancelledError:
                raise
            except Exception as e:  # noqa: BLE001 - the keep-alive must outlive any one odd failure
                self._comm_failed(BusError(f"{type(e).__name__}: {e}"))
                log.exception("Schunk gripper: unexpected error in the bus task")
                await self.clock.sleep(period)

    async def _wait_for_work(self, deadline: float) -> None:
        """Sleep on the clock until ``deadline`` or until :meth:`command` sets a target."""
        self._wake.clear()
        if self._target is not None:
            return
        waiter = asyncio.ensure_future(self._wake.wait())
        sleeper = asyncio.ensure_future(self.clock.sleep_until(deadline))
        try:
            await asyncio.wait({waiter, sleeper}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
            sleeper.cancel()

    # -- polling ------------------------------------------------------------------------

    async def _poll(self) -> None:
        try:
            pos = float(await self._read(ACTUAL_POS, "f"))
            t = self.clock.now()
            code = int(await self._read(ERR_CODE, "B"))
        except BusError as e:
            self._comm_failed(e)
            return
        if self._fails_in_row >= LINK_DOWN_AFTER:
            log.warning("Schunk gripper answers again after %d failed requests", self._fails_in_row)
        self._fails_in_row = 0
        self.link_up = True
        if math.isfinite(pos):
            self.width.publish(self.max_pos - pos, t)
        else:
            self.width.drop("non-finite actual_pos")
        self._on_err_code(code)

    def _comm_failed(self, err: BusError) -> None:
        self.comm_errors += 1
        self._fails_in_row += 1
        self.width.drop("no answer")
        if self._fails_in_row == LINK_DOWN_AFTER:
            self.link_up = False
            log.warning("Schunk gripper on %s stopped answering: %s", self.cfg.port, err)

    def _on_err_code(self, code: int) -> None:
        if code == self.err_code:
            return
        self.err_code = code
        if code == 0:
            return
        if code in MOVE_ERRORS:
            log.info("Schunk gripper: %s (re-acknowledged before the next move)", describe_error(code))
        else:
            self._set_fault(describe_error(code))

    def _set_fault(self, message: str) -> None:
        if self.fault is None:
            log.error("Schunk gripper faulted: %s", message)
        self.fault = message

    # -- commands ----------------------------------------------------------------------------

    async def command(self, width_mm: float, speed_mm_s: float) -> None:
        """Store the target for the bus task and return at once (no bus I/O here)."""
        if not (math.isfinite(width_mm) and math.isfinite(speed_mm_s)):
            raise DeviceError(f"non-finite gripper command ({width_mm}, {speed_mm_s})")
        if self.fault is not None:
            raise DeviceError(f"gripper faulted: {self.fault}",
                              "clear the cause, then acknowledge (power-cycle if it persists)")
        if not self.connected:
            raise DeviceError("gripper not connected")
        self._target = (width_mm, speed_mm_s)
        self._wake.set()

    async def _move(self, width_mm: float, speed_mm_s: float) -> None:
        """set_pos, set_vel (when changed), MOVE_POS; re-ACK first after a move error."""
        if self.fault is not None:
            return
        if self.err_code in MOVE_ERRORS:
            now = self.clock.now()
            while self._reack_times and now - self._reack_times[0] > self.cfg.reack_window_s:
                self._reack_times.popleft()
            if len(self._reack_times) >= self.cfg.max_reacks:
                self._set_fault(f"{describe_error(self.err_code)}, again after {len(self._reack_times)} re-ACKs "
                                f"within {self.cfg.reack_window_s:g} s")
                return
            await self._send_command(CMD_ACK)
            self._reack_times.append(now)
            self.reacks += 1
            self.err_code = 0
        width = min(max(width_mm, self.min_width), self.max_width)
        vel = min(max(speed_mm_s, 0.1), self.max_vel)
        await self._write(SET_POS, "f", self.max_pos - width)
        if vel != self._last_vel:
            await self._write(SET_VEL, "f", vel)
            self._last_vel = vel
        await self._send_command(CMD_MOVE_POS)
        self.moves_sent += 1

    async def stop(self) -> None:
        """STOP now (ahead of any queued target)."""
        self._target = None
        try:
            await self._send_command(CMD_STOP)
        except BusError as e:
            self._comm_failed(e)
            raise DeviceError(f"gripper stop failed: {e}") from None

    async def acknowledge(self) -> None:
        """The operator's reset: ACK, re-read ``err_code``; clears the fault when the module agrees."""
        try:
            await self._send_command(CMD_ACK)
            code = int(await self._read(ERR_CODE, "B"))
        except BusError as e:
            raise DeviceError(f"gripper acknowledge failed: {e}") from None
        self.err_code = code
        self._reack_times.clear()
        if code == 0:
            if self.fault is not None:
                log.info("Schunk gripper fault cleared (%s)", self.fault)
            self.fault = None
        else:
            self.fault = describe_error(code)
            raise DeviceError(f"gripper still reports {self.fault} after an ACK")

    # -- status ------------------------------------------------------------------------------

    def latency_s(self) -> float | None:
        return sum(self._latency) / len(self._latency) if self._latency else None

    def status(self) -> DeviceStatus:
        st = super().status()
        st.latency_s = self.latency_s()
        parts = [self.module] if self.module else []
        if self.fault:
            parts.append(f"FAULT: {self.fault}")
        elif self.err_code:
            parts.append(describe_error(self.err_code))
        if self.connected and not self.link_up:
            parts.append("not answering")
        elif self.connected and not self.is_fresh():
            parts.append("stale")
        if self.comm_errors:
            parts.append(f"{self.comm_errors} failed requests")
        if self.reacks:
            parts.append(f"{self.reacks} re-ACKs")
        st.detail = "; ".join(parts)
        return st

    def health(self) -> str | None:
        if self.fault is not None:
            return f"fault: {self.fault}"
        if not self.link_up:
            return "Modbus link down (no answer to the keep-alive polls)"
        return super().health()


async def probe(c: SchunkConfig, clock: Clock, timeout: float) -> DeviceStatus:
    """Connect within ``timeout``, time a few polls, disconnect; never raises, never overruns."""
    st = DeviceStatus(kind="gripper", driver="schunk", where=c.port)
    g = SchunkEGK(c.model_copy(update={"connect_timeout_s": min(c.connect_timeout_s, timeout)}), clock)
    st.where = g.where

    async def attempt() -> None:
        await g.connect()
        st.connected = True
        t0 = clock.wall()
        n = 0
        while n < 10 and clock.wall() - t0 < 0.5:
            await g._poll()
            n += 1
        dt = clock.wall() - t0
        st.rate_hz = n / dt if dt > 0 else 0.0
        st.latency_s = g.latency_s()
        st.detail = f"{g.module}, stroke {g.min_pos:.1f}..{g.max_pos:.1f} mm"
        if g.comm_errors:
            st.detail += f"; {g.comm_errors} of {n} polls failed"

    try:
        await asyncio.wait_for(attempt(), timeout)
    except asyncio.TimeoutError:
        st.hint = f"no answer within {timeout:.1f} s"
    except DeviceError as e:
        st.detail = str(e)
        st.hint = e.hint or str(e)
    except Exception as e:  # noqa: BLE001 - a probe reports, it does not crash `squeezelab devices`
        st.detail = f"{type(e).__name__}: {e}"
        st.hint = "unexpected error while probing the gripper"
    finally:
        await g.disconnect()
    return st
