"""Settings of the person driver (``squeezelab.drivers.person``), registered for ``rig.hand.driver = "person"``."""

from __future__ import annotations

from typing import Literal

from squeezelab.registry import register_driver
from squeezelab.settings import Strict


@register_driver("hand", device="squeezelab.drivers.person:PersonHand", probe="squeezelab.drivers.person:probe",
                 realtime=True, terminal=True)
class PersonHandConfig(Strict):
    """A person at this terminal squeezes the bottle: each instruction is printed, Enter answers it."""

    driver: Literal["person"] = "person"
