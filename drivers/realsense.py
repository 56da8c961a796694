"""Intel RealSense D435 wrist camera (pyrealsense2).

The camera streams one *native* colour mode (``capture_width`` x
``capture_height`` at ``fps``, ``rgb8`` or ``bgr8``); a policy wants another
size (the paper: 480 x 340, which is not a native mode -- asking for it fails
with "Couldn't resolve requests").  So every frame is centre-cropped to the
policy's aspect ratio and resized to (``height``, ``width``) with a separable
linear resampler in numpy (:class:`Resizer`: area averaging when shrinking,
bilinear when enlarging) -- no OpenCV dependency.

A reader thread waits for frames (``try_wait_for_frames`` releases the GIL)
and publishes each converted RGB frame with its arrival time on the rig clock;
the control loop only ever takes the latest one, never waits.  The frame's
age is ``status().age_s``; a camera that stops delivering leaves that sample
ageing until it is *stale* (older than ``stale_after_s``), which
``status()`` and :meth:`RealSenseCamera.healthy` report.  Empty waits and
malformed frames are counted, never raised into the loop.

With ``playback_file`` the same pipeline replays a recording (``.db3``,
rosbag2, which librealsense 2.59 records; older ``.bag`` files too) instead of
a live camera -- that is also how the tests feed it known frames without a
camera (``tests/test_driver_realsense.py`` records a ``software_device``).
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
from functools import lru_cache

import numpy as np

try:
    import pyrealsense2 as rs
    _IMPORT_PROBLEM: str | None = None
except ModuleNotFoundError:
    raise                           # no pyrealsense2 at all: the rig turns this into a MissingExtra hint
except ImportError as e:            # the wheel is there, a system library is not (libusb-1.0)
    rs = None
    _IMPORT_PROBLEM = str(e)

from squeezelab.clock import Clock
from squeezelab.devices import Camera, DeviceError, DeviceStatus
from squeezelab.drivers.realsense_config import RealSenseConfig

log = logging.getLogger(__name__)

NATIVE_COLOR_MODES = "1920x1080, 1280x720 @ 30/15/6; 960x540, 848x480, 640x480, 640x360, 424x240 @ 60/30/15/6"

#: Software cameras (``rs.software_device`` colour sensors fed by a program -- the fake lab,
#: :mod:`squeezelab.sim.fakelab.camera`) by serial number.  librealsense 2.59 cannot resolve one
#: through ``rs.pipeline``: ``rs2_context_add_software_device`` keeps only a weak reference to the
#: device's info, so the context forgets it at once ("No device connected").  So a camera whose
#: ``serial`` is listed here is opened as ``SOFTWARE_CAMERAS[serial].start(width, height, format, fps)``,
#: which returns what the reader thread needs of a pipeline (``try_wait_for_frames``, ``stop``):
#: the sensor streaming into an ``rs.syncer``, the block the pipeline itself delivers through.
SOFTWARE_CAMERAS: dict = {}


def _import_problem_hint() -> tuple[str, str]:
    msg = f"pyrealsense2 cannot be loaded: {_IMPORT_PROBLEM}"
    if _IMPORT_PROBLEM and "libusb" in _IMPORT_PROBLEM:
        return msg, "install the system libusb: `sudo apt install libusb-1.0-0`"
    return msg, "reinstall the extra: pip install 'squeezelab[realsense]'"


# ---------------------------------------------------------------------------
# Crop and resize (numpy only)
# ---------------------------------------------------------------------------


def crop_box(src_w: int, src_h: int, dst_w: int, dst_h: int) -> tuple[int, int, int, int]:
    """(x0, y0, w, h): the largest centred window of ``src`` with the aspect ratio of ``dst``."""
    target = dst_w / dst_h
    if src_w / src_h > target:
        w, h = min(src_w, round(src_h * target)), src_h
    else:
        w, h = src_w, min(src_h, round(src_w / target))
    return (src_w - w) // 2, (src_h - h) // 2, w, h


def axis_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) resampling matrix: box (area) weights to shrink, bilinear to enlarge.

    Rows sum to 1, so a constant image stays constant; shrinking by an integer
    factor averages exact blocks.
    """
    if n_out <= n_in:
        s = n_in / n_out
        lo = np.arange(n_out)[:, None] * s
        hi = lo + s
        j = np.arange(n_in)[None, :]
        overlap = np.clip(np.minimum(j + 1, hi) - np.maximum(j, lo), 0.0, None)
        w = overlap / s
    else:
        s = n_in / n_out
        src = np.clip((np.arange(n_out) + 0.5) * s - 0.5, 0.0, n_in - 1)
        j0 = np.floor(src).astype(int)
        j1 = np.minimum(j0 + 1, n_in - 1)
        frac = src - j0
        w = np.zeros((n_out, n_in))
        w[np.arange(n_out), j0] += 1.0 - frac
        w[np.arange(n_out), j1] += frac
    w /= w.sum(axis=1, keepdims=True)
    return w.astype(np.float32)


@lru_cache(maxsize=8)
def _weights(n_in: int, n_out: int) -> np.ndarray:
    return axis_weights(n_in, n_out)


class Resizer:
    """Centre-crop ``(src_h, src_w, 3)`` uint8 frames and resize them to ``(dst_h, dst_w, 3)``."""

    def __init__(self, src_h: int, src_w: int, dst_h: int, dst_w: int) -> None:
        self.src_shape = (src_h, src_w, 3)
        self.x0, self.y0, self.cw, self.ch = crop_box(src_w, src_h, dst_w, dst_h)
        self.dst_shape = (dst_h, dst_w, 3)
        self.identity = (self.cw, self.ch) == (dst_w, dst_h)
        self.wy = _weights(self.ch, dst_h)
        self.wx = _weights(self.cw, dst_w)
        # Each output row (column) takes a few input rows (columns): the weights as taps -- indices and
        # weights, K per output -- so a frame is K gathers and multiply-adds per axis.  (The dense
        # product, np.tensordot, went through OpenBLAS, whose worker threads spin after every call:
        # ~0.9 of a core at 30 frames/s on 2 cores, measured in the fake lab.)
        self.iy, self.ty = _taps(self.wy)
        self.ix, self.tx = _taps(self.wx)

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        crop = frame[self.y0:self.y0 + self.ch, self.x0:self.x0 + self.cw]
        if self.identity:
            return np.ascontiguousarray(crop)
        crop = crop.astype(np.float32)
        rows = self.ty[:, 0, None, None] * crop[self.iy[:, 0]]                    # (dst_h, cw, 3)
        for k in range(1, self.iy.shape[1]):
            rows += self.ty[:, k, None, None] * crop[self.iy[:, k]]
        out = self.tx[None, :, 0, None] * rows[:, self.ix[:, 0]]                  # (dst_h, dst_w, 3)
        for k in range(1, self.ix.shape[1]):
            out += self.tx[None, :, k, None] * rows[:, self.ix[:, k]]
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _taps(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A (n_out, n_in) weight matrix as (indices, weights), each (n_out, K): the K non-zero
    weights of each row (fewer are padded with index 0, weight 0)."""
    k = max(1, int((w > 0).sum(axis=1).max()))
    idx = np.zeros((w.shape[0], k), np.intp)
    wts = np.zeros((w.shape[0], k), np.float32)
    for i, row in enumerate(w):
        nz = np.flatnonzero(row > 0)
        idx[i, :len(nz)] = nz
        wts[i, :len(nz)] = row[nz]
    return idx, wts


# ---------------------------------------------------------------------------
# The driver
# ---------------------------------------------------------------------------


class RealSenseCamera(Camera):
    """The D435's colour stream behind the :class:`~squeezelab.devices.Camera` interface."""

    driver = "realsense"

    def __init__(self, cfg: RealSenseConfig, clock: Clock) -> None:
        if rs is None:
            raise DeviceError(*_import_problem_hint())
        super().__init__(clock, cfg.height, cfg.width, cfg.stale_after_s)
        self.cfg = cfg
        self.resize = Resizer(cfg.capture_height, cfg.capture_width, cfg.height, cfg.width)
        self.pipeline: "rs.pipeline | None" = None
        self.device_name = ""
        self.frame_number: int | None = None
        self.empty_waits = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def where(self) -> str:
        c = self.cfg
        src = f"playback {c.playback_file}" if c.playback_file else (f"serial {c.serial}" if c.serial else "first camera")
        return f"{src}, {c.capture_width}x{c.capture_height} {c.format} @ {c.fps} -> {c.width}x{c.height}"

    # -- lifecycle ----------------------------------------------------------------

    def _start(self) -> None:
        """Blocking: configure and start the pipeline (a worker thread runs this)."""
        c = self.cfg
        soft = SOFTWARE_CAMERAS.get(c.serial) if c.serial and not c.playback_file else None
        if soft is not None:
            self.pipeline = soft.start(c.capture_width, c.capture_height, c.format, c.fps)
            self.device_name = soft.name
            return
        config = rs.config()
        if c.playback_file:
            if not os.path.isfile(c.playback_file):
                raise DeviceError(f"no such recording {c.playback_file}")
            config.enable_device_from_file(c.playback_file, repeat_playback=False)
        elif c.serial:
            config.enable_device(c.serial)
        fmt = rs.format.rgb8 if c.format == "rgb8" else rs.format.bgr8
        config.enable_stream(rs.stream.color, c.capture_width, c.capture_height, fmt, c.fps)
        pipe = rs.pipeline()
        try:
            profile = pipe.start(config)
        except RuntimeError as e:
            msg = str(e)
            if "No device connected" in msg:
                raise DeviceError("no RealSense camera found" + (f" with serial {c.serial}" if c.serial else ""),
                                  "plug the D435 into a USB 3 port; `rs-enumerate-devices` lists what librealsense sees"
                                  ) from None
            if "resolve" in msg:
                raise DeviceError(
                    f"the camera offers no {c.capture_width}x{c.capture_height} {c.format} @ {c.fps} colour mode",
                    f"use a native mode ({NATIVE_COLOR_MODES}); on USB 2 fewer modes exist") from None
            raise DeviceError(f"cannot start the RealSense pipeline: {msg}") from None
        dev = profile.get_device()
        if c.playback_file:
            dev.as_playback().set_real_time(c.playback_realtime)
        try:
            self.device_name = dev.get_info(rs.camera_info.name)
        except RuntimeError:
            self.device_name = "RealSense"
        self.pipeline = pipe

    async def connect(self) -> None:
        try:
            await asyncio.wait_for(asyncio.to_thread(self._start), self.cfg.connect_timeout_s)
        except asyncio.TimeoutError:
            raise DeviceError(f"the RealSense pipeline did not start within {self.cfg.connect_timeout_s:.0f} s",
                              "unplug and replug the camera (USB 3 port)") from None
        self._stop.clear()
        self._thread = threading.Thread(target=self._read_loop, name="realsense", daemon=True)
        self._thread.start()
        self.connected = True
        log.info("RealSense %s: %s", self.device_name, self.where)

    async def disconnect(self) -> None:
        self.connected = False
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None:
            await asyncio.to_thread(t.join, self.cfg.frame_timeout_s + 2.0)
        pipe, self.pipeline = self.pipeline, None
        if pipe is not None:
            try:
                await asyncio.to_thread(pipe.stop)
            except RuntimeError:
                pass

    # -- the reader thread ------------------------------------------------------------

    def _read_loop(self) -> None:
        pipe = self.pipeline
        assert pipe is not None
        timeout_ms = int(self.cfg.frame_timeout_s * 1000)
        swap = self.cfg.format == "bgr8"
        while not self._stop.is_set():
            try:
                ok, frames = pipe.try_wait_for_frames(timeout_ms)
            except RuntimeError as e:           # the device went away under us
                self.frames.drop("pipeline error")
                log.warning("RealSense: %s", e)
                self._stop.wait(self.cfg.frame_timeout_s)
                continue
            if not ok:
                self.empty_waits += 1
                continue
            t = self.clock.now()
            color = frames.get_color_frame()
            if not color:
                self.frames.drop("no colour frame")
                continue
            img = np.asanyarray(color.get_data())
            if img.shape != self.resize.src_shape or img.dtype != np.uint8:
                self.frames.drop("unexpected frame shape")
                continue
            if swap:
                img = img[:, :, ::-1]
            try:
                out = self.resize(img)
            except Exception as e:  # noqa: BLE001 - one bad frame must not stop the camera
                self.frames.drop(f"resize failed: {type(e).__name__}")
                continue
            self.frame_number = color.get_frame_number()
            self.frames.publish(out, t)

    # -- status -------------------------------------------------------------------------------

    def frame_age_s(self) -> float | None:
        s = self.frames.latest()
        return None if s is None else self.clock.now() - s.t

    def status(self) -> DeviceStatus:
        st = super().status()
        parts = [self.device_name] if self.device_name else []
        age = self.frame_age_s()
        if self.connected and not self.is_fresh():
            parts.append("stale: no frame yet" if age is None else f"stale: no frame for {age:.2f} s")
        if self.empty_waits:
            parts.append(f"{self.empty_waits} empty waits of {self.cfg.frame_timeout_s:.1f} s")
        st.detail = "; ".join(parts)
        return st



async def probe(c: RealSenseConfig, clock: Clock, timeout: float) -> DeviceStatus:
    """List the cameras librealsense sees and, time permitting, stream briefly; never raises."""
    st = DeviceStatus(kind="camera", driver="realsense")
    if rs is None:
        st.detail, st.hint = _import_problem_hint()
        return st
    st.where = f"{c.capture_width}x{c.capture_height} @ {c.fps}"
    t_start = clock.wall()

    def find() -> None:
        if c.playback_file:
            if not os.path.isfile(c.playback_file):
                raise DeviceError(f"no such recording {c.playback_file}")
            st.detail = f"playback of {c.playback_file}"
            return
        found = [soft.info() for soft in SOFTWARE_CAMERAS.values()]
        for dev in rs.context().query_devices():
            info = {k: (dev.get_info(getattr(rs.camera_info, k)) if dev.supports(getattr(rs.camera_info, k)) else "?")
                    for k in ("name", "serial_number", "usb_type_descriptor", "firmware_version")}
            found.append(info)
        if not found:
            raise DeviceError("no RealSense camera found",
                              "plug the D435 into a USB 3 port; check the udev rules (99-realsense-libusb.rules)")
        pick = next((d for d in found if not c.serial or d["serial_number"] == c.serial), None)
        if pick is None:
            raise DeviceError(f"no camera with serial {c.serial}",
                              "found: " + ", ".join(f"{d['name']} {d['serial_number']}" for d in found))
        st.detail = f"{pick['name']} {pick['serial_number']}, USB {pick['usb_type_descriptor']}, fw {pick['firmware_version']}"
        if pick["usb_type_descriptor"].startswith("2"):
            st.detail += " (USB 2: fewer and slower modes)"

    def stream(seconds: float) -> None:
        cam = RealSenseCamera(c, clock)
        cam._start()
        try:
            pipe = cam.pipeline
            assert pipe is not None
            t0 = clock.wall()
            n = 0
            first = None
            while clock.wall() - t0 < seconds:
                ok, _ = pipe.try_wait_for_frames(int(max(0.05, seconds) * 1000))
                if ok:
                    n += 1
                    if first is None:
                        first = clock.wall() - t0
            dt = clock.wall() - t0
            st.rate_hz = (n - 1) / (dt - first) if first is not None and n > 1 and dt > first else 0.0
            st.latency_s = first
        finally:
            if cam.pipeline is not None:
                cam.pipeline.stop()

    try:
        await asyncio.wait_for(asyncio.to_thread(find), timeout)
    except asyncio.TimeoutError:
        st.hint = f"no answer within {timeout:.1f} s"
        return st
    except DeviceError as e:
        st.detail, st.hint = str(e), e.hint or str(e)
        return st
    except Exception as e:  # noqa: BLE001 - a probe reports, it does not crash `squeezelab devices`
        st.detail, st.hint = f"{type(e).__name__}: {e}", "unexpected error while looking for the camera"
        return st
    st.connected = True
    left = timeout - (clock.wall() - t_start)
    if left > 2.0:                      # enough time to start the stream and count frames
        try:
            await asyncio.wait_for(asyncio.to_thread(stream, min(1.0, left - 1.5)), left - 0.2)
        except asyncio.TimeoutError:
            st.hint = "the camera was found but delivered no frames in time"
        except DeviceError as e:
            st.detail += f"; {e}"
            st.hint = e.hint or str(e)
        except Exception as e:  # noqa: BLE001
            st.detail += f"; streaming failed: {type(e).__name__}: {e}"
            st.hint = "unplug and replug the camera"
    return st
