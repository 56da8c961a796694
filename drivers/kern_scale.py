"""Kern PCB precision balance over RS-232 (pyserial).

The scale talks 8N1 at the baud set in its menu (1200-19200, default 9600).
Two ways to get readings (``rig.scale.mode``):

* ``continuous`` -- the scale's menu is set to ``AU PC``: it sends a line for
  every reading, stable or not (3-4 a second on the PCB 2000-1);
* ``polled`` -- the driver sends ``w`` ("any weight") at ``poll_hz`` and the
  scale answers with one line.

Commands are single ASCII characters without CR LF: ``w`` weight, ``s`` stable
weight, ``t`` tare (no reply).

Every line is 18 characters::

    col  1      'M' or blank
    col  2      '-' or blank (sign)
    cols 3-12   the value, blank-padded on the left
    col  13     blank
    cols 14-16  the unit ('g  '); all blank while the reading is *unstable*
    cols 17-18  CR LF

and an error is 11 blanks + ``Error`` + CR LF.

A reader thread (:class:`~squeezelab.drivers._serial.SerialReader`) reads the
port; :class:`KernParser` cuts the byte stream at CR LF and checks each line
column by column.  Anything that is not a well-formed line -- garbage bytes,
a line truncated when the driver started mid-line, a unit other than grams --
is counted as a drop on the stream (``Stream.drop``) and logged; a line with
garbage glued in front is recovered from its last 16 characters.  Lines split
across reads are simply reassembled.  ``Error`` lines are counted in
``KernScale.errors`` and logged.  Each reading is published with its arrival
time on the rig clock.
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
from dataclasses import dataclass

from squeezelab.clock import Clock
from squeezelab.devices import DeviceError, DeviceStatus, Scale, ScaleReading
from squeezelab.drivers.kern_scale_config import KernScaleConfig

from squeezelab.drivers._serial import SerialReader, log_drop, open_port, sample_probe

log = logging.getLogger(__name__)

BODY_LEN = 16                 # a line without its CR LF
EOL = b"\r\n"
#: Bytes without a line end kept at most (a line is 18); beyond that it is garbage.
MAX_PENDING = 64
_VALUE = re.compile(r"^ *([0-9]+(\.[0-9]*)?|\.[0-9]+)$")


# ---------------------------------------------------------------------------
# Parsing: bytes in, events out (no I/O, no clock)
# ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Reading:
    grams: float
    stable: bool


@dataclass(frozen=True, slots=True)
class ErrorLine:
    """The scale reported ``Error`` (overload, underload, ...)."""


@dataclass(frozen=True, slots=True)
class Drop:
    reason: str
    detail: str = ""


Event = Reading | ErrorLine | Drop


def parse_body(body: bytes) -> Event:
    """Parse one line without its CR LF (exactly 16 bytes for a reading)."""
    if body.strip() == b"Error":
        return ErrorLine()
    if len(body) != BODY_LEN:
        return Drop("short line" if len(body) < BODY_LEN else "long line", repr(body))
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        return Drop("non-ASCII bytes", repr(body))
    mark, sign, value, gap, unit = text[0], text[1], text[2:12], text[12], text[13:16]
    if mark not in "M " or sign not in "- " or gap != " ":
        return Drop("malformed line", repr(body))
    if not _VALUE.match(value):
        return Drop("bad value", repr(body))
    grams = float(value)
    if not math.isfinite(grams):
        return Drop("bad value", repr(body))
    if sign == "-":
        grams = -grams
    unit = unit.strip()
    if unit == "":
        return Reading(grams, stable=False)
    if unit != "g":
        return Drop(f"unit {unit!r} (set the scale to grams)", repr(body))
    return Reading(grams, stable=True)


class KernParser:
    """Cuts a byte stream into lines at CR LF and parses each one.

    ``feed`` may be given any chunking of the stream; a line split across
    chunks is reassembled.  Garbage in front of a line is dropped and the line
    recovered from its last 16 characters.
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Event]:
        self._buf += data
        out: list[Event] = []
        while True:
            end = self._buf.find(EOL)
            if end < 0:
                break
            body = bytes(self._buf[:end])
            del self._buf[: end + len(EOL)]
            if len(body) > BODY_LEN and body.strip() != b"Error":
                tail = parse_body(body[-BODY_LEN:])
                if not isinstance(tail, Drop):
                    out.append(Drop("garbage before a line", repr(body[:-BODY_LEN])))
                    out.append(tail)
                    continue
            out.append(parse_body(body))
        if len(self._buf) > MAX_PENDING:
            # No line end for far longer than a line: garbage.  Keep the tail,
            # which may be the start of the next good line (up to its CR).
            keep = BODY_LEN + 1
            junk = bytes(self._buf[:-keep])
            del self._buf[:-keep]
            out.append(Drop("garbage without line end", f"{len(junk)} bytes"))
        return out


# ---------------------------------------------------------------------------
# The driver
# ---------------------------------------------------------------------------


class KernScale(Scale):
    """A Kern PCB on a serial port, in continuous (AU PC) or polled mode."""

    driver = "kern"

    def __init__(self, cfg: KernScaleConfig, clock: Clock) -> None:
        super().__init__(clock, cfg.stale_after_s)
        self.cfg = cfg
        self.parser = KernParser()
        self.errors = 0                       # 'Error' lines from the scale
        self.tares = 0
        self._reader: SerialReader | None = None

    @property
    def where(self) -> str:
        return f"{self.cfg.port} @ {self.cfg.baud} baud, {self.cfg.mode}"

    # ------------------------------------------------------------------ lifecycle
    async def connect(self) -> None:
        """Open the port, start the reader and wait for a first reading."""
        cfg = self.cfg
        port = await asyncio.to_thread(open_port, cfg.port, cfg.baud)
        self._reader = SerialReader(
            "kern", port, self._on_data, self.clock,
            reopen=lambda: open_port(cfg.port, cfg.baud), on_reopen=self._on_reopen,
        )
        self._reader.start()
        try:
            n = self.weight.count
            if cfg.mode == "polled":
                await self._send(b"w")
            if not await self.clock.wait_until(lambda: self.weight.count > n, cfg.answer_timeout_s, poll=0.02):
                raise DeviceError(
                    f"no reading from the scale on {cfg.port} within {cfg.answer_timeout_s:g} s",
                    hint=(f"set the scale's baud to {cfg.baud} and its mode to "
                          + ("'AU PC' (continuous)" if cfg.mode == "continuous" else "'rE Cr' (remote commands, polled)")
                          + "; RS-232 needs a null-modem cable"),
                )
        except BaseException:
            await self.disconnect()
            raise
        self.connected = True

    async def run(self) -> None:
        """Polled mode: send ``w`` at ``poll_hz``.  Continuous mode needs nothing here."""
        if self.cfg.mode != "polled":
            return
        period = 1.0 / self.cfg.poll_hz
        deadline = self.clock.now()
        while True:
            deadline = max(deadline + period, self.clock.now())   # late: poll now, don't catch up
            await self.clock.sleep_until(deadline)
            try:
                await self._send(b"w")
            except DeviceError as e:          # port gone: the reader reopens it
                log.debug("poll: %s", e)

    async def disconnect(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            await asyncio.to_thread(reader.stop)
        self.connected = False

    # ------------------------------------------------------------------ commands
    async def tare(self) -> None:
        """Send ``t`` and return once a reading taken after the tare has arrived.

        The scale does not answer ``t``; the first line after it may already
        have been on the wire, so the tare counts as done at the *second*
        reading after the command.
        """
        n = self.weight.count
        await self._send(b"t")
        self.tares += 1
        if not await self.clock.wait_until(lambda: self.weight.count >= n + 2, self.cfg.tare_timeout_s, poll=0.02):
            raise DeviceError(f"tare: no reading from the scale within {self.cfg.tare_timeout_s:g} s",
                              hint="check the scale's cable and that it is switched on")
        last = self.weight.latest()
        if last is not None and abs(last.value.grams) > 1.0:
            log.warning("tare: the scale still reads %.1f g after the tare", last.value.grams)

    async def _send(self, cmd: bytes) -> None:
        reader = self._reader
        if reader is None:
            raise DeviceError("the scale is not connected")
        await asyncio.to_thread(reader.write, cmd)

    # ------------------------------------------------------------------ reader thread
    def _on_data(self, data: bytes, t: float) -> None:
        for ev in self.parser.feed(data):
            if isinstance(ev, Reading):
                self.weight.publish(ScaleReading(ev.grams, ev.stable), t)
            elif isinstance(ev, ErrorLine):
                self.errors += 1
                if self.errors <= 5 or self.errors % 100 == 0:
                    log.warning("scale reports Error (overload or underload?) [%d so far]", self.errors)
            else:
                log_drop(log, self.weight, ev.reason, ev.detail)

    def _on_reopen(self) -> None:
        self.parser = KernParser()      # what was pending belonged to the old connection

    def health(self) -> str | None:
        # The reader knows at once when the port vanished (cable pulled): no need to wait for staleness.
        if self.connected and self._reader is not None and not self._reader.up:
            return "port lost (cable or USB adapter unplugged?), reopening"
        return super().health()

    def status(self) -> DeviceStatus:
        st = super().status()
        up = self._reader is not None and self._reader.up
        st.connected = self.connected and up
        parts = [f"{self.errors} Error line(s)"] if self.errors else []
        if self._reader is not None and not self._reader.up:
            parts.append("port lost, reopening")
        st.detail = "; ".join(parts)
        return st


async def probe(c: KernScaleConfig, clock: Clock, timeout: float) -> DeviceStatus:
    """``squeezelab devices``: open the port, wait for a few readings, close (see squeezelab.cli.devices)."""
    return await sample_probe(KernScale(c, clock), timeout, samples=2)
