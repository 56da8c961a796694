"""The manual 'agent': a person squeezes the instrumented bottle by hand.

There is no gripper in a manual trial, so there is nothing to decide: this
object names the agent in the trial files (``agent = "manual"``) and in the
registry, and refuses to be used as a gripper controller.  The trials
themselves run through :mod:`squeezelab.protocols.manual`.
"""

from __future__ import annotations

from typing import ClassVar

from squeezelab.agents.base import Observation, TrialContext


class ManualAgent:
    name: ClassVar[str] = "manual"
    needs: ClassVar[tuple[str, ...]] = ("pressure",)
    p_init: str = "rest"
    setpoint_offset: float = float("nan")
    #: A person looks at the stream, not at the pressure.
    privileged: ClassVar[bool] = False

    def reset(self, context: TrialContext) -> None:
        return None

    def act(self, obs: Observation) -> float:
        raise ValueError("manual trials have no gripper: a person squeezes the bottle (protocols/manual.py)")
