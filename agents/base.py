"""The agent interface: what an agent knows of a trial, what it observes, what it is.

The registry that builds agents from the config is :mod:`squeezelab.agents.registry`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

from squeezelab.episodes import STATE_DIM, TACTILE_SHAPE


@dataclass(frozen=True, slots=True)
class TrialContext:
    """What an agent may know about the trial before it starts."""

    trial: int
    bottle: int
    p_rest: float            # Pa absolute, bottle inverted and not squeezed
    p_init: float            # Pa absolute, where the squeeze to P_init stopped
    control_period: float    # s
    w_min: float             # mm, the hard minimum opening
    w_grasp: float           # mm, the loose grasp of the bottle
    seed: int = 0


@dataclass(frozen=True, slots=True)
class Observation:
    """One control step's view of the rig.

    ``pressure`` is privileged: the PI teacher uses it, learned policies never
    see it.  ``state`` is the policy's :data:`~squeezelab.episodes.STATE_DIM`-vector
    (13: the opening, then 4 taxels x 3 forces, as ``/observations/qpos``).
    """

    t: float                       # s since regulation started
    width: float                   # mm, measured opening
    tactile: np.ndarray            # TACTILE_SHAPE (4, 3), N
    pressure: float                # Pa absolute (privileged)
    image: np.ndarray | None = None   # (H, W, 3) uint8
    trigger: float | None = None   # 0..1 (teleop)
    command_width: float | None = None   # mm, the opening commanded so far

    @property
    def state(self) -> np.ndarray:
        out = np.empty(STATE_DIM, dtype=np.float32)
        out[0] = self.width
        out[1:] = np.asarray(self.tactile, dtype=np.float32).reshape(TACTILE_SHAPE[0] * TACTILE_SHAPE[1])
        return out


@runtime_checkable
class Agent(Protocol):
    name: ClassVar[str]
    #: True when the agent reads the pressure (the teacher), False for what a deployed robot could run.
    privileged: ClassVar[bool]
    #: The devices whose readings the agent acts on; the control loop checks their health each step
    #: (beside those the protocol state needs): e.g. ("pressure", "gripper") for the PI teacher.
    needs: ClassVar[tuple[str, ...]]
    #: How its trials start: "random" (the protocol squeezes to a random P_init first) or "rest".
    p_init: str
    #: Pa above P_rest the agent regulates the pressure to; NaN for an agent without a setpoint.
    setpoint_offset: float

    def reset(self, context: TrialContext) -> None: ...

    def act(self, obs: Observation) -> float: ...
