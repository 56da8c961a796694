"""The PI teacher (the paper's equation 1), on the bottle pressure.

    u[k] = Kp e[k] + I[k]
    I[k] = alpha I[k-1] + Ki Ts e[k]

``e[k] = P[k] - setpoint`` in Pa with ``setpoint = P_rest + offset`` (1.2 kPa
in the paper), and ``u[k]`` the relative gripper move in mm: with this sign
convention both gains are positive -- too much pressure opens the gripper,
too little closes it.  ``alpha`` < 1 is the exponential back-off of the
integral.  ``Ts`` is the control period.
"""

from __future__ import annotations

import math
from typing import ClassVar

from squeezelab.agents.base import Observation, TrialContext


class PIAgent:
    name: ClassVar[str] = "pi"
    privileged: ClassVar[bool] = True
    needs: ClassVar[tuple[str, ...]] = ("pressure", "gripper")
    p_init: str = "random"

    def __init__(self, kp: float, ki: float, alpha: float, setpoint_offset: float) -> None:
        self.kp = kp
        self.ki = ki
        self.alpha = alpha
        self.setpoint_offset = setpoint_offset
        self.setpoint = math.nan
        self.ts = math.nan
        self.integral = 0.0

    @classmethod
    def from_config(cls, c) -> "PIAgent":
        return cls(c.kp_mm_pa, c.ki_mm_pa_s, c.alpha, c.setpoint_offset_pa)

    def reset(self, context: TrialContext) -> None:
        self.setpoint = context.p_rest + self.setpoint_offset
        self.ts = context.control_period
        self.integral = 0.0

    def act(self, obs: Observation) -> float:
        e = obs.pressure - self.setpoint
        self.integral = self.alpha * self.integral + self.ki * self.ts * e
        return self.kp * e + self.integral
