"""Constant-speed squeezing: close at a fixed speed from the start (the paper's
counter-example that shows a constant flow needs reactive squeezing)."""

from __future__ import annotations

import math
from typing import ClassVar

from squeezelab.agents.base import Observation, TrialContext


class ConstantSpeedAgent:
    name: ClassVar[str] = "constant"
    privileged: ClassVar[bool] = False
    needs: ClassVar[tuple[str, ...]] = ("gripper",)
    p_init: str = "rest"
    setpoint_offset: float = float("nan")

    def __init__(self, speed_mm_s: float) -> None:
        if not math.isfinite(speed_mm_s) or speed_mm_s < 0:
            raise ValueError(f"closing speed must be a finite number >= 0 mm/s, got {speed_mm_s!r}")
        self.speed = speed_mm_s
        self.ts = math.nan

    def reset(self, context: TrialContext) -> None:
        self.ts = context.control_period

    def act(self, obs: Observation) -> float:
        return -self.speed * self.ts
