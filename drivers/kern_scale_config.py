"""Settings of the Kern scale driver (``squeezelab.drivers.kern_scale``),
registered for ``rig.scale.driver = "kern"``.

A light module: it imports no SDK, so the config can be read (and checked)
without the driver's extra installed.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from squeezelab.registry import register_driver
from squeezelab.settings import Finite, StaleAfter, Strict, Timeout


@register_driver("scale", device="squeezelab.drivers.kern_scale:KernScale", probe="squeezelab.drivers.kern_scale:probe")
class KernScaleConfig(Strict):
    """Kern PCB over RS-232 (pyserial)."""

    driver: Literal["kern"] = "kern"
    port: str = "/dev/ttyUSB1"
    baud: Literal[1200, 2400, 4800, 9600, 19200] = 9600
    mode: Literal["continuous", "polled"] = Field(
        "continuous", description="continuous: scale menu AU PC (it streams); polled: send 'w' at poll_hz")
    poll_hz: Finite(gt=0, le=20) = Field(4.0, description="a Kern PCB answers at most ~10 times a second")
    answer_timeout_s: Timeout = Field(3.0, description="connect: wait this long for a first reading")
    tare_timeout_s: Timeout = Field(5.0, description="tare: wait this long for a reading after 't'")
    stale_after_s: StaleAfter = 1.5
