"""Settings of the Gello trigger driver (``squeezelab.drivers.gello_trigger``),
registered for ``rig.trigger.driver = "gello"``.

A light module: it imports no SDK, so the config can be read (and checked)
without the driver's extra installed.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_validator

from squeezelab.registry import register_driver
from squeezelab.settings import Finite, StaleAfter, Strict


@register_driver("trigger", device="squeezelab.drivers.gello_trigger:GelloTrigger",
                 probe="squeezelab.drivers.gello_trigger:probe", extra="gello")
class GelloTriggerConfig(Strict):
    """The Gello arm's trigger: one Dynamixel servo, protocol 2.0."""

    driver: Literal["gello"] = "gello"
    WHO: ClassVar[str] = "person"  # who squeezes it (the episodes' `operator` attribute)
    port: str = "/dev/ttyUSB2"
    baud: Literal[9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000] = 57600
    servo_id: int = Field(7, ge=0, le=252)
    # Present Position in extended-position mode counts turns: three either way is more than a trigger travels.
    open_deg: Finite(ge=-1080, le=1080) = Field(20.0, description="Present Position (deg) with the trigger released")
    closed_deg: Finite(ge=-1080, le=1080) = Field(-22.0, description="Present Position (deg) fully squeezed")
    poll_hz: Finite(gt=0, le=1000) = Field(
        200.0, description="Present Position reads per second (reader thread; a Dynamixel answers up to ~1 kHz)")
    retry_backoff_s: Finite(gt=0, le=60) = Field(0.1, description="pause after a failed read before the next try")
    stale_after_s: StaleAfter = 0.25

    @model_validator(mode="after")
    def _distinct_angles(self) -> "GelloTriggerConfig":
        if abs(self.closed_deg - self.open_deg) < 1.0:
            raise ValueError("open_deg and closed_deg must differ by at least 1 degree (run `squeezelab calibrate-trigger`)")
        return self
