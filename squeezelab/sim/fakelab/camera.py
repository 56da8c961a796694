"""A fake RealSense D435 colour camera: a ``pyrealsense2.software_device`` fed live frames.

The frames come from a callback (``render() -> (H, W, 3) uint8 RGB``) at ``fps``, pushed with
``software_sensor.on_video_frame`` -- real librealsense frames (``rs.frame`` objects with their
frame numbers, timestamps and profile), consumed by the real driver
(:class:`squeezelab.drivers.realsense.RealSenseCamera`) through an ``rs.syncer``.

What is not the live-camera path: ``rs.pipeline``'s device resolution.  In librealsense 2.59,
``software_device.add_to(context)`` registers only a weak reference to the device's info
(``rs2_context_add_software_device`` makes the info, hands it to the context's
``_playback_devices`` map of ``weak_ptr`` and drops it), so ``query_devices`` never lists it
and ``pipeline.start`` says "No device connected".  The driver therefore looks a software
camera up by serial in :data:`squeezelab.drivers.realsense.SOFTWARE_CAMERAS` and reads the
sensor through a syncer -- the block the pipeline itself delivers frames through -- keeping its
own reader thread, crop, resize, drop counting and staleness unchanged.

Only the offered native mode opens (the driver asks for ``capture_width`` x ``capture_height``
``format`` @ ``fps``; another request is the driver's "no such colour mode" error).
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np
import pyrealsense2 as rs

from squeezelab.devices import DeviceError


class _SyncerPipe:
    """What the driver's reader thread and probe use of an ``rs.pipeline``."""

    def __init__(self, camera: "FakeRealSense") -> None:
        self.camera = camera
        self.syncer = rs.syncer(2)

    def try_wait_for_frames(self, timeout_ms: int):
        return self.syncer.try_wait_for_frames(timeout_ms)

    def stop(self) -> None:
        self.camera._release(self)


class FakeRealSense:
    """One software D435 colour sensor; :meth:`start` is what the driver calls (by serial)."""

    name = "Intel RealSense D435 (fake lab software device)"

    def __init__(self, *, serial: str, width: int, height: int, fps: int, render: Callable[[], np.ndarray],
                 fmt: str = "rgb8") -> None:
        self.serial = serial
        self.width, self.height, self.fps, self.fmt = width, height, fps, fmt
        self.render = render
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.name, self.name)
        self.device.register_info(rs.camera_info.serial_number, serial)
        self.device.register_info(rs.camera_info.firmware_version, "5.16.0.1")
        self.device.register_info(rs.camera_info.usb_type_descriptor, "3.2")
        self.sensor = self.device.add_sensor("RGB Camera")
        intr = rs.intrinsics()
        intr.width, intr.height = width, height
        intr.fx = intr.fy = 0.9 * width
        intr.ppx, intr.ppy = width / 2, height / 2
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = rs.stream.color, 0, 0
        vs.width, vs.height, vs.fps, vs.bpp = width, height, fps, 3
        vs.fmt = rs.format.rgb8 if fmt == "rgb8" else rs.format.bgr8
        vs.intrinsics = intr
        self.profile = self.sensor.add_video_stream(vs)
        self._lock = threading.Lock()
        self._consumer: _SyncerPipe | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.paused = False            # True: the camera stops delivering (a cable pulled)
        #: frame numbers sent, and the first pixel of each (what the test compares)
        self.sent = 0
        self.frame_number = 0

    # -- what the driver sees -----------------------------------------------------------

    def info(self) -> dict[str, str]:
        return {"name": self.name, "serial_number": self.serial, "usb_type_descriptor": "3.2",
                "firmware_version": "5.16.0.1"}

    def start(self, width: int, height: int, fmt: str, fps: int) -> _SyncerPipe:
        if (width, height, fmt, fps) != (self.width, self.height, self.fmt, self.fps):
            raise DeviceError(f"the camera offers no {width}x{height} {fmt} @ {fps} colour mode",
                              f"the fake lab's camera streams {self.width}x{self.height} {self.fmt} @ {self.fps}")
        with self._lock:
            if self._consumer is not None:
                raise DeviceError("the camera is in use by another pipeline")
            pipe = _SyncerPipe(self)
            self.sensor.open(self.profile)
            self.sensor.start(pipe.syncer)
            self._consumer = pipe
        return pipe

    def _release(self, pipe: _SyncerPipe) -> None:
        with self._lock:
            if self._consumer is not pipe:
                return
            self._consumer = None
            try:
                self.sensor.stop()
                self.sensor.close()
            except RuntimeError:
                pass

    # -- the camera's own side: a frame every 1/fps s -------------------------------------

    def run(self) -> "FakeRealSense":
        self._stop.clear()
        self._thread = threading.Thread(target=self._feed, name="fakelab-camera", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        with self._lock:
            pipe = self._consumer
        if pipe is not None:
            self._release(pipe)

    def _feed(self) -> None:
        period = 1.0 / self.fps
        next_t = time.monotonic()
        vprofile = self.profile.as_video_stream_profile()
        while not self._stop.is_set():
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))
            if next_t < time.monotonic() - 5 * period:
                next_t = time.monotonic()          # fell far behind (a stalled machine): skip, do not burst
            with self._lock:
                streaming = self._consumer is not None
            if not streaming or self.paused:
                continue
            img = np.ascontiguousarray(self.render(), dtype=np.uint8)
            if self.fmt == "bgr8":
                img = np.ascontiguousarray(img[:, :, ::-1])
            f = rs.software_video_frame()
            f.pixels = img
            f.bpp, f.stride = 3, self.width * 3
            f.timestamp = time.time() * 1000.0
            f.domain = rs.timestamp_domain.system_time
            f.frame_number = self.frame_number
            f.profile = vprofile
            with self._lock:
                if self._consumer is None:
                    continue
                self.sensor.on_video_frame(f)
            self.frame_number += 1
            self.sent += 1
