"""Settings of the RealSense wrist camera driver (``squeezelab.drivers.realsense``),
registered for ``rig.camera.driver = "realsense"``.

A light module: it imports no SDK, so the config can be read (and checked)
without the driver's extra installed.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from squeezelab.registry import register_driver
from squeezelab.settings import Finite, StaleAfter, Strict, Timeout


@register_driver("camera", device="squeezelab.drivers.realsense:RealSenseCamera", probe="squeezelab.drivers.realsense:probe",
                 extra="realsense")
class RealSenseConfig(Strict):
    """Intel RealSense D435 wrist camera (pyrealsense2): a native colour mode,
    centre-cropped to the policy's aspect ratio and resized to (height, width)."""

    driver: Literal["realsense"] = "realsense"
    serial: str | None = Field(None, description="pick one camera by serial number (default: the first found)")
    capture_width: int = Field(640, ge=16, le=4096,
                               description="a native colour mode, e.g. 640x480, 848x480, 1280x720 (D4xx: up to 1920)")
    capture_height: int = Field(480, ge=16, le=4096)
    fps: int = Field(30, ge=1, le=90)
    format: Literal["rgb8", "bgr8"] = Field("rgb8", description="native pixel format asked of the camera; frames are RGB either way")
    height: int = Field(72, ge=16, le=1080)
    width: int = Field(96, ge=16, le=1920)
    frame_timeout_s: Finite(gt=0, le=60) = Field(1.0, description="one wait of the reader thread for a frame")
    connect_timeout_s: Timeout = 10.0
    playback_file: str | None = Field(None, description="replay a recording (.db3 or .bag) instead of a live camera")
    playback_realtime: bool = Field(True, description="replay at the recorded pace (false: as fast as read)")
    stale_after_s: StaleAfter = 0.25
