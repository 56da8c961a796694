"""Limits that hold whatever the agent says, enforced in the gripper layer.

Every move any agent (PI, teleop, a learned policy, the protocol itself)
asks for goes through :class:`SafeGripper`:

* a non-finite move raises :class:`UnsafeAction` (the trial ends as ``fault``);
* a move is clipped to ``max_step_mm`` per control cycle;
* the commanded opening never goes below ``W_min`` nor above the gripper's
  own maximum.

The commanded target is tracked here (not re-read from the measured width)
so that small moves accumulate exactly, as the PI law assumes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from squeezelab.config import SafetyConfig
from squeezelab.devices import Gripper


class UnsafeAction(ValueError):
    pass


@dataclass(frozen=True, slots=True)
class AppliedMove:
    requested: float    # what the agent asked for (mm)
    applied: float      # what was commanded after the limits (mm)
    target: float       # the commanded opening (mm)
    limited: bool       # True when a limit changed the request


class SafeGripper:
    def __init__(self, gripper: Gripper, safety: SafetyConfig, control_period: float) -> None:
        self.gripper = gripper
        self.w_min = safety.w_min_mm
        self.max_step = safety.max_step_mm
        self.max_speed = safety.max_speed_mm_s
        self.period = control_period
        self.target: float | None = None
        self.limited_steps = 0

    @property
    def w_max(self) -> float:
        return self.gripper.max_width

    def clamp(self, width: float) -> float:
        return min(max(width, self.w_min), self.w_max)

    def sync_target(self) -> float:
        """Take the measured opening as the commanded one (after moves made outside the loop)."""
        s = self.gripper.width.latest()
        if s is None:
            raise UnsafeAction("no gripper reading to start from")
        self.target = self.clamp(s.value)
        return self.target

    async def move_to(self, width: float, speed: float, wait: bool = True, timeout: float = 15.0) -> bool:
        """A protocol move (grasp, release, open), within the same limits."""
        if not (math.isfinite(width) and math.isfinite(speed)):
            raise UnsafeAction(f"non-finite gripper move ({width}, {speed})")
        w = self.clamp(width)
        v = min(max(speed, 0.1), self.max_speed)
        self.target = w
        if wait:
            return await self.gripper.move_to(w, v, timeout=timeout)
        await self.gripper.command(w, v)
        return True

    async def step(self, move: float) -> AppliedMove:
        """One control cycle's relative move (mm, negative closes)."""
        if not isinstance(move, (int, float)) or not math.isfinite(move):
            raise UnsafeAction(f"non-finite action {move!r}")
        if self.target is None:
            self.sync_target()
        assert self.target is not None
        step = min(max(move, -self.max_step), self.max_step)
        new = self.clamp(self.target + step)
        applied = new - self.target
        limited = abs(applied - move) > 1e-9
        if limited:
            self.limited_steps += 1
        if applied != 0.0:
            # Finish the move within about one period; never faster than the limit.
            speed = min(self.max_speed, max(0.2, 1.5 * abs(applied) / self.period))
            await self.gripper.command(new, speed)
        self.target = new
        return AppliedMove(float(move), float(applied), float(new), limited)

    def at_w_min(self, tol: float = 0.1) -> bool:
        """True when the commanded opening is at W_min and the gripper got there."""
        if self.target is None or self.target > self.w_min + 1e-9:
            return False
        s = self.gripper.width.latest()
        return s is not None and s.value <= self.w_min + tol
