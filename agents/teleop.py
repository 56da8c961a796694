"""Teleoperation through the Gello trigger (the paper's Teleop agent).

The trigger's position maps linearly to the gripper opening:

    target = W_grasp - trigger * (W_grasp - W_min)

so a released trigger (0) is the loose grasp of the bottle
(``protocol.grasp_width_mm``) and a fully squeezed one (1) is the minimum
opening W_min (``safety.w_min_mm``, 20 mm).  The action is the relative move
from the opening commanded so far to that target; the rig's
:class:`~squeezelab.safety.SafeGripper` then limits it like any agent's move
(at most ``safety.max_step_mm`` per step, never below W_min), so a trigger
yanked shut closes the gripper at the safety speed, not at once.

The agent is pure: the trigger value arrives in the observation (whoever
squeezes it -- a person on the Gello, a person at the keyboard, or the
simulated operator -- is none of its business).
"""

from __future__ import annotations

import math
from typing import ClassVar

from squeezelab.agents.base import Observation, TrialContext


class TeleopAgent:
    name: ClassVar[str] = "teleop"
    needs: ClassVar[tuple[str, ...]] = ("trigger", "gripper")
    p_init: str = "rest"
    setpoint_offset: float = float("nan")
    #: The operator watches the stream, never the pressure.
    privileged: ClassVar[bool] = False

    def __init__(self) -> None:
        self.w_grasp = math.nan
        self.w_min = math.nan

    @classmethod
    def from_config(cls, c: object | None = None) -> "TeleopAgent":
        """Build from :class:`~squeezelab.config.TeleopConfig` (the mapping's ends come from the trial context)."""
        return cls()

    def reset(self, context: TrialContext) -> None:
        if not context.w_grasp > context.w_min:
            raise ValueError(
                f"the loose grasp ({context.w_grasp} mm) must be wider than W_min ({context.w_min} mm)")
        self.w_grasp = context.w_grasp
        self.w_min = context.w_min

    def target(self, trigger: float) -> float:
        """The opening (mm) a trigger position asks for; the value is clipped to 0..1."""
        x = min(1.0, max(0.0, trigger))
        return self.w_grasp - x * (self.w_grasp - self.w_min)

    def act(self, obs: Observation) -> float:
        trig = obs.trigger
        if trig is None or not math.isfinite(trig):
            raise ValueError("no trigger reading (is the trigger connected?)")
        if math.isnan(self.w_grasp):
            raise ValueError("reset() was not called before act()")
        current = obs.command_width if obs.command_width is not None else obs.width
        if current is None or not math.isfinite(current):
            raise ValueError("no gripper opening to move from")
        return self.target(trig) - current
