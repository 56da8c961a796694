"""Settings of the UR3 arm driver (``squeezelab.drivers.ur3``), registered for ``rig.arm.driver = "ur3"``.

A light module: it imports no SDK, so the config can be read (and checked)
without the driver's extra installed.
"""

from __future__ import annotations

import math
from typing import ClassVar, Literal

from pydantic import Field, field_validator

from squeezelab.registry import register_driver
from squeezelab.settings import PositiveFloat, Strict


@register_driver("arm", device="squeezelab.drivers.ur3:UR3Arm", probe="squeezelab.drivers.ur3:probe", extra="ur",
                 sdk=("rtde_control", "rtde_receive"))
class UR3Config(Strict):
    """UR3 over ur-rtde, run in a child process."""

    driver: Literal["ur3"] = "ur3"
    REQUIRED: ClassVar[tuple[str, ...]] = ("host",)
    host: str | None = Field(None, description="the UR3's IP address (required; no default on purpose)")
    speed: PositiveFloat = Field(0.25, description="moveL tool speed, m/s")
    acceleration: PositiveFloat = Field(1.2, description="moveL tool acceleration, m/s^2")
    joint_speed: PositiveFloat = Field(1.05, description="moveJ speed of the leading joint, rad/s")
    joint_acceleration: PositiveFloat = Field(1.4, description="moveJ acceleration, rad/s^2")
    stop_acceleration: PositiveFloat = Field(10.0, description="stopL/stopJ deceleration")
    call_timeout_s: PositiveFloat = Field(30.0, description="the longest one whole move may take")
    command_timeout_s: PositiveFloat = Field(5.0, description="the longest one ur_rtde call may block the arm process")
    connect_timeout_s: PositiveFloat = Field(20.0, description="start of the arm process and the ur_rtde handshake")
    heartbeat_timeout_s: PositiveFloat = Field(3.0, description="silence of an idle arm process before it counts as hung")
    state_hz: PositiveFloat = Field(20.0, description="rate of state reports from the arm process")
    position_tolerance_m: PositiveFloat = 0.002
    rotation_tolerance_rad: PositiveFloat = 0.02
    joint_tolerance_rad: PositiveFloat = 0.01
    joint_poses: dict[str, list[float]] = Field(
        default_factory=dict,
        description="joint targets (rad) for poses reached with moveJ; the other poses use moveL to the TCP pose",
    )
    poses: dict[str, list[float]] = Field(
        default_factory=lambda: {
            "holder": [0.30, -0.20, 0.25, 0.0, 3.1416, 0.0],
            "grasp": [0.30, -0.20, 0.12, 0.0, 3.1416, 0.0],
            "above_scale": [0.30, 0.10, 0.35, 0.0, 3.1416, 0.0],
            "inverted": [0.30, 0.10, 0.35, 3.1416, 0.0, 0.0],
            "upright": [0.30, 0.10, 0.35, 0.0, 3.1416, 0.0],
        },
        description="TCP poses [x, y, z, rx, ry, rz] (m, rotation vector)",
    )

    @field_validator("poses")
    @classmethod
    def _six(cls, v: dict[str, list[float]]) -> dict[str, list[float]]:
        for name, pose in v.items():
            if len(pose) != 6 or not all(math.isfinite(x) for x in pose):
                raise ValueError(f"pose {name!r} must be 6 finite numbers [x, y, z, rx, ry, rz]")
        return v

    @field_validator("joint_poses")
    @classmethod
    def _six_joints(cls, v: dict[str, list[float]]) -> dict[str, list[float]]:
        for name, q in v.items():
            if len(q) != 6 or not all(math.isfinite(x) for x in q):
                raise ValueError(f"joint pose {name!r} must be 6 finite joint angles (rad)")
        return v
