"""Settings of the magnetic tactile fingertip driver (``squeezelab.drivers.magtouch``),
registered for ``rig.tactile.driver = "magtouch"``.

A light module: it imports no SDK, so the config can be read (and checked)
without the driver's extra installed.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from squeezelab.registry import register_driver
from squeezelab.settings import PositiveFloat, Strict


@register_driver("tactile", device="squeezelab.drivers.magtouch:MagTouch", probe="squeezelab.drivers.magtouch:probe")
class MagTouchConfig(Strict):
    """The magnetic 2x2 fingertip, read by an Arduino over USB serial."""

    driver: Literal["magtouch"] = "magtouch"
    port: str = "/dev/ttyACM0"
    baud: int = 115200
    calibration: str | None = Field(None, description="npz/json calibration file (never a pickle); required")
    baseline_samples: int = Field(100, ge=1, description="untouched frames averaged at start as the zero field")
    baseline_timeout_s: PositiveFloat = Field(10.0, description="connect: wait this long for the baseline")
    lsb_xy_ut: PositiveFloat = Field(0.150, description="MLX90393 x/y sensitivity (GAIN 7, RES 0), uT/LSB")
    lsb_z_ut: PositiveFloat = Field(0.242, description="MLX90393 z sensitivity (GAIN 7, RES 0), uT/LSB")
    taxel_order: list[int] = Field([3, 2, 0, 1], description="published taxel i = PCB taxel taxel_order[i]")
    stale_after_s: PositiveFloat = 0.25

    @field_validator("taxel_order")
    @classmethod
    def _permutation(cls, v: list[int]) -> list[int]:
        if sorted(v) != [0, 1, 2, 3]:
            raise ValueError("taxel_order must be a permutation of [0, 1, 2, 3]")
        return v
