"""Settings of the simulated drivers -- the twins in :mod:`squeezelab.sim.devices` and who squeezes
on the simulated rig -- registered once each (:mod:`squeezelab.registry`).

These are the drivers' own settings (``[rig.<kind>]``: how stale a sample
may be, the camera's size).  The simulator's physics and noise models are
in ``[sim]`` (:mod:`squeezelab.sim.params`).  Who squeezes is a device like
any other: the trigger's driver says who moves the simulated Gello trigger
(nobody, the operator model or a person at the keyboard) and the hand's who
squeezes the bottle in the manual trials.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_validator

from squeezelab.registry import register_driver
from squeezelab.settings import Finite, StaleAfter, Strict


@register_driver("pressure", device="squeezelab.sim.devices:SimPressure", simulated=True, default=True)
class SimPressureConfig(Strict):
    """The simulated bottle's MS5803 on BLE (its noise and timing: ``[sim.devices.pressure]``)."""

    driver: Literal["sim"] = "sim"
    stale_after_s: StaleAfter = 0.25


@register_driver("scale", device="squeezelab.sim.devices:SimScale", simulated=True, default=True)
class SimScaleConfig(Strict):
    """The simulated Kern scale (``[sim.devices.scale]``)."""

    driver: Literal["sim"] = "sim"
    stale_after_s: StaleAfter = 1.5


@register_driver("tactile", device="squeezelab.sim.devices:SimTactile", simulated=True, default=True)
class SimTactileConfig(Strict):
    """The simulated 2x2 magnetic fingertip (``[sim.devices.tactile]``)."""

    driver: Literal["sim"] = "sim"
    stale_after_s: StaleAfter = 0.25


@register_driver("camera", device="squeezelab.sim.devices:SimCamera", simulated=True, default=True)
class SimCameraConfig(Strict):
    """The rendered wrist camera (``[sim.devices.camera]``)."""

    driver: Literal["sim"] = "sim"
    height: int = Field(72, ge=16, le=1080)
    width: int = Field(96, ge=16, le=1920)
    fps: Finite(gt=0, le=1000) = Field(30.0, description="frames per second; 1000 is a high-speed camera")
    stale_after_s: StaleAfter = 0.25


@register_driver("camera", device=None)
class NoCameraConfig(Strict):
    """No camera: episodes carry no images (faster simulation, scoring-only datasets)."""

    driver: Literal["none"] = "none"


@register_driver("gripper", device="squeezelab.sim.devices:SimGripper", simulated=True, default=True)
class SimGripperConfig(Strict):
    """The simulated Schunk EGK 40 (``[sim.devices.gripper]``)."""

    driver: Literal["sim"] = "sim"
    stale_after_s: StaleAfter = 0.25


@register_driver("arm", device="squeezelab.sim.devices:SimArm", simulated=True, default=True)
class SimArmConfig(Strict):
    """The simulated UR3: named poses with durations (``[sim.devices.arm]``)."""

    driver: Literal["sim"] = "sim"


# ---------------------------------------------------------------------------
# Who squeezes the trigger, on the simulated rig
# ---------------------------------------------------------------------------


@register_driver("trigger", device="squeezelab.sim.devices:SimTrigger", simulated=True)
class SimTriggerConfig(Strict):
    """A simulated Gello trigger that nobody squeezes: it stays released."""

    driver: Literal["sim"] = "sim"
    WHO: ClassVar[str] = "nobody"  # who squeezes it (the episodes' `operator` attribute)
    rate_hz: Finite(gt=0, le=1000) = Field(100.0, description="readings per second (a Dynamixel: up to ~1 kHz)")
    stale_after_s: StaleAfter = 0.25


@register_driver("trigger", device="squeezelab.sim.operator:OperatorTrigger", simulated=True, default=True)
class SimOperatorTriggerConfig(Strict):
    """The simulated Gello trigger squeezed by the operator model (``[sim.operator]``)."""

    driver: Literal["sim-operator"] = "sim-operator"
    WHO: ClassVar[str] = "model"  # who squeezes it (the episodes' `operator` attribute)
    rate_hz: Finite(gt=0, le=1000) = Field(
        100.0, description="readings per second (the model is sampled at this rate; a Dynamixel: up to ~1 kHz)")
    stale_after_s: StaleAfter = 0.25


@register_driver("trigger", device="squeezelab.sim.keyboard:KeyboardTrigger", probe="squeezelab.sim.keyboard:probe",
                 simulated=True, realtime=True, terminal=True)
class KeyboardTriggerConfig(Strict):
    """The simulated Gello trigger moved by you at the keyboard, in real time."""

    driver: Literal["keyboard"] = "keyboard"
    WHO: ClassVar[str] = "keyboard"  # who squeezes it (the episodes' `operator` attribute)
    step: Finite(gt=0, le=0.5) = Field(
        0.005, description="trigger change per press of up/down or k/j")
    big_step: Finite(gt=0, le=1) = Field(
        0.05, description="trigger change per press of page up/down or K/J")
    rate_hz: Finite(gt=0, le=1000) = Field(100.0, description="readings per second (a Dynamixel: up to ~1 kHz)")
    stale_after_s: StaleAfter = 0.25

    @model_validator(mode="after")
    def _steps(self) -> "KeyboardTriggerConfig":
        if self.step > self.big_step:
            raise ValueError(f"step ({self.step:g}) must not exceed big_step ({self.big_step:g})")
        return self


@register_driver("trigger", device=None)
class NoTriggerConfig(Strict):
    """No trigger: teleoperation is not possible on this rig."""

    driver: Literal["none"] = "none"
    WHO: ClassVar[str] = "nobody"  # who squeezes it (the episodes' `operator` attribute)


# ---------------------------------------------------------------------------
# Who squeezes the bottle by hand (manual trials), on the simulated rig
# ---------------------------------------------------------------------------


@register_driver("hand", device="squeezelab.sim.hand:SimHand", simulated=True, default=True)
class SimHandConfig(Strict):
    """Simulated people squeezing the simulated bottle by hand (``[sim.hand]``)."""

    driver: Literal["sim"] = "sim"
