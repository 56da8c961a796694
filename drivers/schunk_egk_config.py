"""Settings of the Schunk EGK gripper driver (``squeezelab.drivers.schunk_egk``),
registered for ``rig.gripper.driver = "schunk"``.

A light module: it imports no SDK, so the config can be read (and checked)
without the driver's extra installed.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from squeezelab.registry import register_driver
from squeezelab.settings import Baud, Finite, StaleAfter, Strict, Timeout


@register_driver("gripper", device="squeezelab.drivers.schunk_egk:SchunkEGK", probe="squeezelab.drivers.schunk_egk:probe",
                 extra="gripper")
class SchunkConfig(Strict):
    """Schunk EGK 40 over Modbus RTU (pymodbus).

    ``port`` is a serial device or any pyserial URL, e.g. ``socket://HOST:PORT``
    for an RS-485-to-Ethernet gateway (or the UR e-Series tool RS-485 URCap)."""

    driver: Literal["schunk"] = "schunk"
    port: str = "/dev/ttyUSB0"
    baud: Baud = 115200
    parity: Literal["N", "E", "O"] = Field("E", description="bkstools: 8E1; some SCHUNK firmware/ROS setups use N")
    stopbits: Literal[1, 2] = 1
    slave: int = Field(12, ge=1, le=247)
    timeout_s: Finite(gt=0, le=10) = Field(
        0.05, description="answer timeout of one Modbus request (s; the module drops the link after ~50 ms anyway)")
    retries: int = Field(1, ge=0, le=5, description="repeats of a request that got no (valid) answer")
    keepalive_s: Finite(gt=0, le=0.05) = Field(
        0.04, description="poll period of actual_pos; the module drops communication after ~50 ms of silence"
    )
    connect_timeout_s: Timeout = 3.0
    max_reacks: int = Field(
        3, ge=0, le=100, description="automatic re-ACKs of a blocked/aborted move within reack_window_s before a fault"
    )
    reack_window_s: Finite(gt=0, le=3600) = 2.0
    stale_after_s: StaleAfter = 0.25
