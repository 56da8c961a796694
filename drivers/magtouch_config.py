"""Settings of the magnetic tactile fingertip driver (``squeezelab.drivers.magtouch``),
registered for ``rig.tactile.driver = "magtouch"``.

A light module: it imports no SDK, so the config can be read (and checked)
without the driver's extra installed.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator

from squeezelab.registry import register_driver
from squeezelab.settings import Baud, Finite, StaleAfter, Strict, Timeout


@register_driver("tactile", device="squeezelab.drivers.magtouch:MagTouch", probe="squeezelab.drivers.magtouch:probe")
class MagTouchConfig(Strict):
    """The magnetic 2x2 fingertip, read by an Arduino over USB serial."""

    driver: Literal["magtouch"] = "magtouch"
    port: str = "/dev/ttyACM0"
    baud: Baud = 115200
    calibration: str | None = Field(None, description="npz/json calibration file (never a pickle); required")
    baseline_samples: int = Field(100, ge=1, le=100_000,
                                  description="untouched frames averaged at start as the zero field")
    baseline_timeout_s: Timeout = Field(10.0, description="connect: wait this long for the baseline")
    # The MLX90393's sensitivities run from 0.15 uT/LSB (GAIN 7, RES 0) to ~10 uT/LSB (GAIN 0, RES 3).
    lsb_xy_ut: Finite(gt=0, le=100) = Field(0.150, description="MLX90393 x/y sensitivity (GAIN 7, RES 0), uT/LSB")
    lsb_z_ut: Finite(gt=0, le=100) = Field(0.242, description="MLX90393 z sensitivity (GAIN 7, RES 0), uT/LSB")
    taxel_order: list[Annotated[int, Field(ge=0, le=3)]] = Field(
        [3, 2, 0, 1], description="published taxel i = PCB taxel taxel_order[i]")
    stale_after_s: StaleAfter = 0.25

    @field_validator("taxel_order")
    @classmethod
    def _permutation(cls, v: list[int]) -> list[int]:
        if sorted(v) != [0, 1, 2, 3]:
            raise ValueError("taxel_order must be a permutation of [0, 1, 2, 3]")
        return v
