"""The RealSense driver without a camera: frames recorded in the test, played back through rs.pipeline.

pyrealsense2 2.59 cannot feed an ``rs.pipeline`` from a ``software_device``
directly, but it can *record* one (``rs.recorder``, rosbag2 ``.db3``) and the
pipeline plays that file back (``config.enable_device_from_file``) through the
same code path as a live camera: ``pipe.start``, ``try_wait_for_frames``,
``get_color_frame``.  The test frames are built so that the expected output is
known independently of the resizer (exact 8x8 blocks, a border the crop must
remove, the frame index in every pixel).
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest
import pyrealsense2 as rs

from squeezelab.clock import RealtimeClock
from squeezelab import registry
from squeezelab.config import Config
from squeezelab.drivers.realsense_config import RealSenseConfig
from squeezelab.devices import DeviceError
from squeezelab.drivers import realsense
from squeezelab.drivers.realsense import RealSenseCamera, Resizer, axis_weights, crop_box

W, H, FPS = 640, 480, 30


def clock() -> RealtimeClock:
    return RealtimeClock(switch_interval_s=None)


def record(path: Path, frames: list[np.ndarray], fmt: str = "rgb8", fps: int = FPS) -> Path:
    """Record ``frames`` (H, W, 3 uint8) as a colour stream of a software device into ``path`` (.db3)."""
    h, w = frames[0].shape[:2]
    dev = rs.software_device()
    sensor = dev.add_sensor("Color")
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = w, h, 600.0, 600.0, w / 2, h / 2
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp = rs.stream.color, 0, 0, w, h, fps, 3
    vs.fmt = rs.format.rgb8 if fmt == "rgb8" else rs.format.bgr8
    vs.intrinsics = intr
    profile = sensor.add_video_stream(vs)
    recorder = rs.recorder(str(path), dev)
    sink = rs.frame_queue(len(frames) + 1)
    sensor.open(profile)
    sensor.start(sink)
    for i, img in enumerate(frames):
        f = rs.software_video_frame()
        f.pixels = np.ascontiguousarray(img)
        f.bpp, f.stride = 3, w * 3
        f.timestamp = i * 1000.0 / fps
        f.domain = rs.timestamp_domain.hardware_clock
        f.frame_number = i
        f.profile = profile.as_video_stream_profile()
        sensor.on_video_frame(f)
    sensor.stop()
    sensor.close()
    del recorder
    return path


def pattern(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A random (h, w, 3) uint8 image with values in [0, 150] (room for +10 per frame index)."""
    return np.random.default_rng(seed).integers(0, 151, (h, w, 3), dtype=np.uint8)


def upscaled(p: np.ndarray, k: int) -> np.ndarray:
    return np.kron(p, np.ones((k, k, 1), np.uint8))


async def until(cond, timeout: float = 15.0) -> bool:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        await asyncio.sleep(0.01)
    return True


def cam_cfg(path: Path, **over: object) -> RealSenseConfig:
    base = dict(playback_file=str(path), capture_width=W, capture_height=H, fps=FPS, format="rgb8",
                height=60, width=80, playback_realtime=False, stale_after_s=0.3, frame_timeout_s=0.2)
    base.update(over)
    return RealSenseConfig(**base)


async def collect(cam: RealSenseCamera, n: int) -> list:
    """The frames of an n-frame recording: all n, or as many as came before the last one."""
    cam.frames.keep_history = True
    await cam.connect()
    try:
        assert await until(lambda: cam.frames.count >= n or (cam.frame_number or 0) >= n - 1)
        return cam.frames.drain()
    finally:
        await cam.disconnect()


# ---------------------------------------------------------------------------
# Crop and resize
# ---------------------------------------------------------------------------


def test_crop_box_keeps_the_policy_aspect_ratio() -> None:
    assert crop_box(640, 480, 80, 60) == (0, 0, 640, 480)
    assert crop_box(640, 480, 80, 40) == (0, 80, 640, 320)       # wider policy: rows cut
    assert crop_box(640, 480, 60, 60) == (80, 0, 480, 480)       # square: columns cut
    x0, y0, w, h = crop_box(640, 480, 480, 340)                  # the paper's 480x340
    assert (w, h) == (640, 453) and y0 == 13


def test_resampling_weights() -> None:
    for n_in, n_out in ((640, 96), (453, 340), (100, 100), (2, 4), (7, 3)):
        w = axis_weights(n_in, n_out)
        assert w.shape == (n_out, n_in) and np.allclose(w.sum(axis=1), 1.0) and (w >= 0).all()
    # bilinear enlargement of [0, 255] to 4 pixels (half-pixel centres)
    up = axis_weights(2, 4) @ np.array([0.0, 255.0])
    assert np.allclose(up, [0.0, 63.75, 191.25, 255.0])
    # area shrink 3 -> 2: pixel 1 is split between both outputs
    assert np.allclose(axis_weights(3, 2), [[2 / 3, 1 / 3, 0], [0, 1 / 3, 2 / 3]])


def test_resizer_averages_exact_blocks_and_preserves_a_constant() -> None:
    p = pattern(60, 80, seed=1)
    assert np.array_equal(Resizer(480, 640, 60, 80)(upscaled(p, 8)), p)
    flat = np.full((480, 640, 3), 77, np.uint8)
    out = Resizer(480, 640, 340, 480)(flat)
    assert out.shape == (340, 480, 3) and (out == 77).all()


# ---------------------------------------------------------------------------
# Frames in -> frames out, through a played-back recording
# ---------------------------------------------------------------------------


@pytest.mark.realtime
async def test_recorded_frames_come_out_resized_in_order(tmp_path: Path) -> None:
    base = pattern(60, 80, seed=2)
    frames = [upscaled(base + np.uint8(10 * i), 8) for i in range(8)]
    path = record(tmp_path / "frames.db3", frames)
    cam = RealSenseCamera(cam_cfg(path), clock())
    got = await collect(cam, len(frames))
    # The reader keeps the latest frame: on a loaded machine librealsense's playback
    # may hand over fewer frames than were recorded, but every frame that comes out
    # must be exactly one recorded frame, cropped and resized, in recording order.
    assert len(got) >= len(frames) // 2
    indices = []
    for s in got:
        assert s.value.shape == (60, 80, 3) and s.value.dtype == np.uint8
        match = [i for i in range(len(frames)) if np.array_equal(s.value, base + np.uint8(10 * i))]
        assert len(match) == 1, "an output frame that is no recorded frame"
        indices.append(match[0])
    assert indices == sorted(indices) and len(set(indices)) == len(indices)
    ts = [s.t for s in got]
    assert all(b >= a for a, b in zip(ts, ts[1:]))
    assert cam.frame_number == indices[-1]


@pytest.mark.realtime
async def test_crop_removes_the_border_for_a_wider_policy(tmp_path: Path) -> None:
    inner = pattern(40, 80, seed=3)
    img = np.full((H, W, 3), 255, np.uint8)          # a border no output pixel may see
    img[80:400] = upscaled(inner, 8)
    path = record(tmp_path / "crop.db3", [img] * 3)
    cam = RealSenseCamera(cam_cfg(path, height=40, width=80), clock())
    got = await collect(cam, 3)
    assert np.array_equal(got[-1].value, inner)


@pytest.mark.realtime
async def test_bgr_frames_are_delivered_as_rgb(tmp_path: Path) -> None:
    rgb = pattern(60, 80, seed=4)
    path = record(tmp_path / "bgr.db3", [upscaled(rgb[:, :, ::-1], 8)] * 3, fmt="bgr8")
    cam = RealSenseCamera(cam_cfg(path, format="bgr8"), clock())
    got = await collect(cam, 3)
    assert np.array_equal(got[-1].value, rgb)


@pytest.mark.realtime
async def test_a_camera_that_stops_delivering_goes_stale(tmp_path: Path) -> None:
    path = record(tmp_path / "short.db3", [upscaled(pattern(60, 80, seed=5), 8)] * 4)
    cam = RealSenseCamera(cam_cfg(path, playback_realtime=True), clock())
    await cam.connect()
    try:
        assert await until(lambda: cam.frames.count >= 1)
        # the recording ends: no more frames, the latest one ages
        assert await until(lambda: not cam.is_fresh())
        n = cam.frames.count
        assert await until(lambda: cam.empty_waits >= 2)
        st = cam.status()
        assert "stale: no frame for" in st.detail and st.age_s is not None and st.age_s > 0.3
        assert not cam.healthy() and cam.frames.count == n
        assert cam._thread is not None and cam._thread.is_alive()
    finally:
        await cam.disconnect()
    assert cam._thread is None


@pytest.mark.realtime
async def test_a_mode_the_stream_does_not_have_is_a_clear_error(tmp_path: Path) -> None:
    path = record(tmp_path / "mode.db3", [np.zeros((H, W, 3), np.uint8)] * 2)
    cam = RealSenseCamera(cam_cfg(path, capture_width=480, capture_height=340), clock())
    with pytest.raises(DeviceError, match="no 480x340 rgb8 @ 30 colour mode") as e:
        await cam.connect()
    assert "native mode" in (e.value.hint or "")
    with pytest.raises(DeviceError, match="no such recording"):
        await RealSenseCamera(cam_cfg(tmp_path / "missing.db3"), clock()).connect()


# ---------------------------------------------------------------------------
# probe() and the registry
# ---------------------------------------------------------------------------


def config_with(camera: RealSenseConfig) -> Config:
    cfg = Config()
    cfg.rig.camera = camera
    return cfg


@pytest.mark.realtime
async def test_probe_of_the_live_camera_returns_within_the_timeout() -> None:
    t0 = time.monotonic()
    st = await realsense.probe(RealSenseConfig(), clock(), timeout=5.0)
    assert time.monotonic() - t0 < 5.5
    if len(rs.context().query_devices()) == 0:          # CI: no camera attached
        assert not st.connected and "no RealSense camera found" in st.detail and "USB 3" in st.hint
    else:                                               # a developer's desk with a D435
        assert st.connected and "USB" in st.detail


@pytest.mark.realtime
async def test_probe_of_a_recording(tmp_path: Path) -> None:
    path = record(tmp_path / "probe.db3", [np.zeros((H, W, 3), np.uint8)] * 30)
    st = await realsense.probe(cam_cfg(path, playback_realtime=True), clock(), timeout=4.0)
    assert st.connected and "playback" in st.detail and st.rate_hz > 0


def test_registry_builds_the_driver(tmp_path: Path) -> None:
    cam = registry.spec("camera", "realsense").build(config_with(cam_cfg(tmp_path / "x.db3")), clock())
    assert isinstance(cam, RealSenseCamera) and (cam.height, cam.width) == (60, 80)
