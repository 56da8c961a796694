"""The MagTouch 2x2 magnetic tactile fingertip, read by an Arduino over USB serial (pyserial).

Wire format (115200 baud, 8N1), one frame per reading::

    0xAA | taxel 0: x y z | taxel 1: x y z | taxel 2: x y z | taxel 3: x y z
           each value 2 bytes big-endian, sent bitwise-NOT: count = ~((b0 << 8) + b1) & 0xFFFF

25 bytes a frame.  From counts to forces, in this order:

1. **Framing** (:class:`FrameSync`).  In sync, a frame is taken once its 25
   bytes start with 0xAA *and* the next frame's 0xAA follows them -- a byte
   lost or added on the wire then costs that frame (``bad frame length``)
   instead of shifting its last value.  The price is one frame of latency.
   Out of sync (at start, or after such a frame) the driver looks for an
   offset where 0xAA repeats every 25 bytes three times.  A 0xAA inside the
   data can fake that while the data byte stays constant; several candidates
   are settled by plausibility: the real boundary gives values that change
   little between frames and from the last good frame.  Skipped bytes are
   counted as one ``resync`` drop.
2. **Overflow correction** (:class:`Unwrapper`).  The 16-bit counts wrap
   around (a field near zero flips between 0xFFFF and 0x0000).  Per channel,
   a jump of ``|delta| >= 2**11`` between consecutive frames that is a small
   step modulo 2**16 is a wrap and shifts that channel's cycle offset by
   2**16.  A jump that is large modulo 2**16 too is not physical: the frame is
   dropped (``implausible jump``), and after three such frames in a row the
   new level is accepted (a real, violent change).
3. **Field**: counts x MLX90393 sensitivity (GAIN 7, RES 0: 0.150 uT/LSB for
   x, y and 0.242 uT/LSB for z).  The reference code's constant offset of
   sensitivity x 2**16 is left out: it cancels in step 4.
4. **Baseline**: the mean field of the first ``baseline_samples`` (100) frames
   after connecting -- the fingertip must not be touched then (the gripper is
   open when the rig connects).  ``connect()`` returns once it is taken.
5. **Calibration**: the 12 baseline-subtracted fields -> 12 forces by the
   polynomial ridge model in the calibration file
   (:mod:`squeezelab.drivers.magtouch_calibration`; npz or JSON, never a pickle).
   **Without a calibration file the driver refuses to start** (a clear
   DeviceError): uncalibrated "forces" would be silent garbage in the dataset.
6. **Clamp** Fx, Fy to [-5, 5] N and Fz to [-10, 0] N (the calibrated range).
7. **Reorder** taxels: published taxel ``i`` is PCB taxel ``taxel_order[i]``
   (default [3, 2, 0, 1]), and publish a (4, 3) float32 array in N with the
   frame's arrival time.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

import numpy as np

from squeezelab.clock import Clock
from squeezelab.devices import DeviceError, DeviceStatus, Tactile
from squeezelab.drivers.magtouch_config import MagTouchConfig
from squeezelab.episodes import TACTILE_SHAPE, TAXELS

from squeezelab.drivers._serial import SerialReader, log_drop, open_port, sample_probe
from squeezelab.drivers.magtouch_calibration import CalibrationError, MagTouchCalibration, load

log = logging.getLogger(__name__)

HEADER = 0xAA
CHANNELS = TAXELS * TACTILE_SHAPE[1]     # 12: (x, y, z) per taxel
FRAME_LEN = 1 + 2 * CHANNELS            # 25 bytes
CONFIRM = 3                             # headers in a row that establish sync
MAX_AMBIGUOUS = 20                      # frames to wait for one candidate when there is no history
WRAP = 1 << 16
JUMP = 1 << 11
REANCHOR = 3                            # implausible frames in a row accepted as a real change
FXY_LIMIT_N = 5.0
FZ_MIN_N, FZ_MAX_N = -10.0, 0.0


def decode_counts(payload: bytes | bytearray | memoryview) -> np.ndarray:
    """The 24 data bytes of a frame -> 12 counts (uint16), undoing the bitwise NOT."""
    return np.invert(np.frombuffer(bytes(payload), dtype=">u2")).astype(np.uint16)


def modular_step(raw: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """The smallest signed change from ``prev`` to ``raw`` modulo 2**16."""
    d = raw.astype(np.int64) - prev.astype(np.int64)
    return (d + WRAP // 2) % WRAP - WRAP // 2


@dataclass(frozen=True, slots=True)
class Drop:
    reason: str
    detail: str = ""


class FrameSync:
    """Cuts the byte stream into frames; finds the frame boundary again after corruption."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.synced = False
        self._skipped = 0
        self._ambiguous = 0

    def feed(self, data: bytes, reference: np.ndarray | None = None) -> tuple[list[np.ndarray], list[Drop]]:
        """Frames (12 counts each) completed by ``data``, and what was dropped.

        ``reference`` (the last good counts) settles which of several possible
        frame boundaries is the real one.
        """
        self._buf += data
        frames: list[np.ndarray] = []
        drops: list[Drop] = []
        buf = self._buf
        while True:
            if self.synced:
                # A frame counts once the next one's header confirms its length.
                if len(buf) < FRAME_LEN + 1:
                    break
                if buf[0] != HEADER:
                    self.synced = False
                    continue
                if buf[FRAME_LEN] != HEADER:
                    drops.append(Drop("bad frame length"))
                    self.synced = False
                    self._skip(1)
                    continue
                frames.append(decode_counts(buf[1:FRAME_LEN]))
                del buf[:FRAME_LEN]
                continue
            if not self._hunt(reference if not frames else frames[-1], drops):
                break
        return frames, drops

    def _hunt(self, reference: np.ndarray | None, drops: list[Drop]) -> bool:
        """Try to regain sync; False when more bytes are needed."""
        buf = self._buf
        if len(buf) < CONFIRM * FRAME_LEN:
            return False
        candidates = [o for o in range(FRAME_LEN) if all(buf[o + k * FRAME_LEN] == HEADER for k in range(CONFIRM))]
        if not candidates:
            self._skip(FRAME_LEN)
            return True
        if len(candidates) > 1:
            # Settle it by plausibility: the real boundary gives values that change
            # little from frame to frame (and from the last good frame); a false one
            # pairs a low byte with the next value's high byte, so noise in the low
            # byte becomes jumps of 256 counts.
            scores = sorted((self._roughness(o, reference), o) for o in candidates)
            if scores[0][0] < scores[1][0]:
                candidates = [scores[0][1]]
            elif self._ambiguous < MAX_AMBIGUOUS:
                self._ambiguous += 1          # a tie: wait for the data to vary
                self._skip(FRAME_LEN)
                return True
            else:
                log.warning("magtouch: frame boundary ambiguous (constant data with a 0xAA byte); "
                            "taking the first candidate")
        self._skip(candidates[0])
        self.synced = True
        self._ambiguous = 0
        if self._skipped:
            drops.append(Drop("resync", f"skipped {self._skipped} bytes"))
            self._skipped = 0
        return True

    def _roughness(self, offset: int, reference: np.ndarray | None) -> int:
        """How much the values jump if the frames start at ``offset`` (lower is more plausible)."""
        buf = self._buf
        first = decode_counts(buf[offset + 1:offset + FRAME_LEN])
        second = decode_counts(buf[offset + FRAME_LEN + 1:offset + 2 * FRAME_LEN])
        score = int(np.abs(modular_step(second, first)).sum())
        if reference is not None:
            score += int(np.abs(modular_step(first, reference)).sum())
        return score

    def _skip(self, n: int) -> None:
        del self._buf[:n]
        self._skipped += n


class Unwrapper:
    """Overflow correction: per-channel cycle offsets of 2**16, and the plausibility check."""

    def __init__(self) -> None:
        self.prev: np.ndarray | None = None          # last accepted raw counts (uint16)
        self.cycles = np.zeros(CHANNELS, dtype=np.int64)
        self.wraps = 0
        self.reanchors = 0
        self._rejected = 0

    def __call__(self, raw: np.ndarray) -> np.ndarray | None:
        """Unwrapped counts (int64), or None for an implausible frame."""
        raw64 = raw.astype(np.int64)
        if self.prev is not None:
            d = raw64 - self.prev.astype(np.int64)
            step = modular_step(raw, self.prev)
            plausible = np.abs(step) < JUMP
            if not plausible.all():
                self._rejected += 1
                if self._rejected < REANCHOR:
                    return None
                self.reanchors += 1
                log.warning("magtouch: %d implausible frames in a row; accepting the new level", self._rejected)
            wrapped = plausible & (np.abs(d) >= JUMP)
            self.cycles -= np.sign(d) * wrapped
            self.wraps += int(wrapped.sum())
        self._rejected = 0
        self.prev = raw.astype(np.uint16)
        return raw64 + self.cycles * WRAP


def load_calibration(path: str | None) -> MagTouchCalibration:
    """The fingertip's calibration, or a DeviceError that says what to do."""
    if path is None:
        raise DeviceError(
            "no calibration file configured for the tactile fingertip",
            hint="set rig.tactile.calibration to your fingertip's .npz/.json file (docs/real-rig.md, MagTouch)",
        )
    try:
        return load(path)
    except CalibrationError as e:
        raise DeviceError(f"tactile calibration: {e}",
                          hint="write the file with squeezelab.drivers.magtouch_calibration.save()") from None


class MagTouch(Tactile):
    """The fingertip on a serial port: frames -> fields -> baseline -> calibrated (4, 3) forces."""

    driver = "magtouch"

    def __init__(self, cfg: MagTouchConfig, clock: Clock) -> None:
        super().__init__(clock, cfg.stale_after_s)
        self.cfg = cfg
        self.lsb = np.tile([cfg.lsb_xy_ut, cfg.lsb_xy_ut, cfg.lsb_z_ut], TAXELS)
        self.order = np.asarray(cfg.taxel_order, dtype=np.intp)
        self.calibration: MagTouchCalibration | None = None
        self.baseline: np.ndarray | None = None      # (12,) uT
        self.field: np.ndarray | None = None         # latest (12,) uT, before the baseline
        self._baseline_frames: list[np.ndarray] = []
        self._sync = FrameSync()
        self._unwrap = Unwrapper()
        self._reader: SerialReader | None = None

    @property
    def where(self) -> str:
        return f"{self.cfg.port} @ {self.cfg.baud} baud"

    # ------------------------------------------------------------------ lifecycle
    async def connect(self) -> None:
        """Open the port, load the calibration, and return once the baseline is taken."""
        cfg = self.cfg
        port = await asyncio.to_thread(open_port, cfg.port, cfg.baud)
        try:
            self.calibration = load_calibration(cfg.calibration)
            self._baseline_frames = []
            self.baseline = None
            self._reader = SerialReader("magtouch", port, self._on_data, self.clock,
                                        reopen=lambda: open_port(cfg.port, cfg.baud), on_reopen=self._on_reopen)
            port = None
            self._reader.start()
            if not await self.clock.wait_until(lambda: self.baseline is not None, cfg.baseline_timeout_s, poll=0.02):
                got = len(self._baseline_frames)
                raise DeviceError(
                    f"fingertip on {cfg.port}: {got} of {cfg.baseline_samples} baseline frames "
                    f"within {cfg.baseline_timeout_s:g} s",
                    hint="is the Arduino's fingertip firmware running at "
                         f"{cfg.baud} baud? (0xAA + 24 data bytes per frame)",
                )
        except BaseException:
            if port is not None:
                port.close()
            await self.disconnect()
            raise
        self.connected = True

    async def disconnect(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            await asyncio.to_thread(reader.stop)
        self.connected = False

    # ------------------------------------------------------------------ reader thread
    def _on_data(self, data: bytes, t: float) -> None:
        frames, drops = self._sync.feed(data, reference=self._unwrap.prev)
        for d in drops:
            log_drop(log, self.forces, d.reason, d.detail)
        for raw in frames:
            self._on_frame(raw, t)

    def _on_frame(self, raw: np.ndarray, t: float) -> None:
        counts = self._unwrap(raw)
        if counts is None:
            log_drop(log, self.forces, "implausible jump")
            return
        field = counts * self.lsb
        self.field = field
        if self.baseline is None:
            self._baseline_frames.append(field)
            if len(self._baseline_frames) >= self.cfg.baseline_samples:
                self.baseline = np.mean(self._baseline_frames, axis=0)
                log.info("magtouch: baseline taken from %d frames", len(self._baseline_frames))
            return
        forces = self.forces_for(field)
        if forces is None:
            log_drop(log, self.forces, "non-finite force")
            return
        self.forces.publish(forces, t)

    def forces_for(self, field: np.ndarray) -> np.ndarray | None:
        """Field (12,) uT -> clamped, reordered (4, 3) float32 forces in N (None if not finite)."""
        assert self.calibration is not None and self.baseline is not None
        f = self.calibration.predict(field - self.baseline).reshape(TACTILE_SHAPE)
        if not np.isfinite(f).all():
            return None
        f[:, :2] = np.clip(f[:, :2], -FXY_LIMIT_N, FXY_LIMIT_N)
        f[:, 2] = np.clip(f[:, 2], FZ_MIN_N, FZ_MAX_N)
        return f[self.order].astype(np.float32)

    def _on_reopen(self) -> None:
        self._sync = FrameSync()      # the cycle offsets and baseline stay: same magnets, same sensor

    def status(self) -> DeviceStatus:
        st = super().status()
        st.connected = self.connected and self._reader is not None and self._reader.up
        parts = []
        if self.baseline is None:
            parts.append(f"baseline {len(self._baseline_frames)}/{self.cfg.baseline_samples}")
        if self._unwrap.wraps:
            parts.append(f"{self._unwrap.wraps} wrap(s) corrected")
        st.detail = "; ".join(parts)
        return st


async def probe(c: MagTouchConfig, clock: Clock, timeout: float) -> DeviceStatus:
    """``squeezelab devices``: open the port, take the baseline, wait for a few force samples, close."""
    return await sample_probe(MagTouch(c, clock), timeout, samples=3)
