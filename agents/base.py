"""The agent interface, and the registry that builds agents from the config."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Protocol, runtime_checkable

import numpy as np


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
    see it.  ``state`` is the policy's 13-vector (opening + 4 x 3 forces).
    """

    t: float                       # s since regulation started
    width: float                   # mm, measured opening
    tactile: np.ndarray            # (4, 3) N
    pressure: float                # Pa absolute (privileged)
    image: np.ndarray | None = None   # (H, W, 3) uint8
    trigger: float | None = None   # 0..1 (teleop)
    command_width: float | None = None   # mm, the opening commanded so far

    @property
    def state(self) -> np.ndarray:
        out = np.empty(13, dtype=np.float32)
        out[0] = self.width
        out[1:] = np.asarray(self.tactile, dtype=np.float32).reshape(12)
        return out


@runtime_checkable
class Agent(Protocol):
    name: ClassVar[str]
    #: True when the agent reads the pressure (the teacher), False for what a deployed robot could run.
    privileged: ClassVar[bool]

    def reset(self, context: TrialContext) -> None: ...

    def act(self, obs: Observation) -> float: ...


def _pi(cfg: Any, **kw: Any) -> Agent:
    from squeezelab.agents.pi import PIAgent
    return PIAgent.from_config(cfg.agents.pi)


def _constant(cfg: Any, speed: float | None = None, **kw: Any) -> Agent:
    from squeezelab.agents.constant import ConstantSpeedAgent
    c = cfg.agents.constant
    return ConstantSpeedAgent(c.speed_mm_s if speed is None else speed)


def _teleop(cfg: Any, **kw: Any) -> Agent:
    from squeezelab.agents.teleop import TeleopAgent
    return TeleopAgent.from_config(cfg.agents.teleop)


def _manual(cfg: Any, **kw: Any) -> Agent:
    from squeezelab.agents.manual import ManualAgent
    return ManualAgent()


def _act(cfg: Any, checkpoint: Any = None, temporal_ensemble: float | None = None, **kw: Any) -> Agent:
    """The trained ACT policy; needs ``checkpoint`` (a checkpoint folder or file) and torch."""
    from squeezelab.config import ConfigError

    if checkpoint is None:
        raise ConfigError("agent 'act' needs a trained checkpoint: run `squeezelab eval --checkpoint CKPT`")
    from squeezelab.agents.act.policy import ACTAgent

    a = cfg.agents.act
    coeff = a.temporal_ensemble_coeff if temporal_ensemble is None else temporal_ensemble
    return ACTAgent.from_checkpoint(checkpoint, temporal_ensemble_coeff=coeff, precision=a.precision,
                                    threads=a.threads, compile=a.compile)


#: name -> factory(config, **options).  Other issues register here (teleop, manual, act).
AGENTS: dict[str, Callable[..., Agent]] = {
    "pi": _pi,
    "constant": _constant,
    "act": _act,
    "teleop": _teleop,
    "manual": _manual,
}


def make_agent(name: str, cfg: Any, **options: Any) -> Agent:
    try:
        factory = AGENTS[name]
    except KeyError:
        raise ValueError(f"unknown agent {name!r} (known: {', '.join(sorted(AGENTS))})") from None
    return factory(cfg, **options)
