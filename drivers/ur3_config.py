"""Settings of the UR3 arm driver (``squeezelab.drivers.ur3``), registered for ``rig.arm.driver = "ur3"``.

A light module: it imports no SDK, so the config can be read (and checked)
without the driver's extra installed.
"""

from __future__ import annotations

import math
from typing import ClassVar, Literal

from pydantic import Field

from squeezelab.registry import register_driver
from squeezelab.settings import Finite, Strict, Timeout

#: A TCP position (m) in the base frame: 2 m either way is beyond the reach of any UR (UR3 0.5 m,
#: UR20 1.75 m).  A rotation-vector component (rad): a full turn either way.
_METRES = Finite(ge=-2.0, le=2.0)
_ROTATION = Finite(ge=-2 * math.pi, le=2 * math.pi)
#: [x, y, z, rx, ry, rz]: six finite numbers, each in its range.
TcpPose = tuple[_METRES, _METRES, _METRES, _ROTATION, _ROTATION, _ROTATION]
#: Six joint angles (rad): a UR's joints turn at most +-360 degrees.
_JOINT = Finite(ge=-2 * math.pi, le=2 * math.pi)
JointPose = tuple[_JOINT, _JOINT, _JOINT, _JOINT, _JOINT, _JOINT]


@register_driver("arm", device="squeezelab.drivers.ur3:UR3Arm", probe="squeezelab.drivers.ur3:probe", extra="ur",
                 sdk=("rtde_control", "rtde_receive"))
class UR3Config(Strict):
    """UR3 over ur-rtde, run in a child process."""

    driver: Literal["ur3"] = "ur3"
    REQUIRED: ClassVar[tuple[str, ...]] = ("host",)
    host: str | None = Field(None, description="the UR3's IP address (required; no default on purpose)")
    # Speeds and accelerations: ur_rtde refuses more than 3 m/s and 150 m/s^2 of the tool, 3.14 rad/s
    # and 40 rad/s^2 of a joint (its UR_*_MAX), so a larger value is refused here, before connecting.
    speed: Finite(gt=0, le=3.0) = Field(0.25, description="moveL tool speed, m/s")
    acceleration: Finite(gt=0, le=150.0) = Field(1.2, description="moveL tool acceleration, m/s^2")
    joint_speed: Finite(gt=0, le=3.14) = Field(1.05, description="moveJ speed of the leading joint, rad/s")
    joint_acceleration: Finite(gt=0, le=40.0) = Field(1.4, description="moveJ acceleration, rad/s^2")
    stop_acceleration: Finite(gt=0, le=150.0) = Field(10.0, description="stopL/stopJ deceleration")
    call_timeout_s: Timeout = Field(30.0, description="the longest one whole move may take")
    command_timeout_s: Timeout = Field(5.0, description="the longest one ur_rtde call may block the arm process")
    connect_timeout_s: Timeout = Field(20.0, description="start of the arm process and the ur_rtde handshake")
    heartbeat_timeout_s: Timeout = Field(3.0, description="silence of an idle arm process before it counts as hung")
    state_hz: Finite(gt=0, le=500) = Field(
        20.0, description="rate of state reports from the arm process (RTDE runs at most 500 Hz)")
    position_tolerance_m: Finite(gt=0, le=0.1) = Field(0.002, description="m; 10 cm is no longer 'reached'")
    rotation_tolerance_rad: Finite(gt=0, le=math.pi) = 0.02
    joint_tolerance_rad: Finite(gt=0, le=math.pi) = 0.01
    joint_poses: dict[str, JointPose] = Field(
        default_factory=dict,
        description="joint targets (rad) for poses reached with moveJ; the other poses use moveL to the TCP pose",
    )
    poses: dict[str, TcpPose] = Field(
        default_factory=lambda: {
            "holder": (0.30, -0.20, 0.25, 0.0, 3.1416, 0.0),
            "grasp": (0.30, -0.20, 0.12, 0.0, 3.1416, 0.0),
            "above_scale": (0.30, 0.10, 0.35, 0.0, 3.1416, 0.0),
            "inverted": (0.30, 0.10, 0.35, 3.1416, 0.0, 0.0),
            "upright": (0.30, 0.10, 0.35, 0.0, 3.1416, 0.0),
        },
        description="TCP poses [x, y, z, rx, ry, rz] (m, rotation vector)",
    )
