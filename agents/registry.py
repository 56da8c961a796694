"""The agent registry: builds an agent from its name and the config.

:mod:`squeezelab.agents.base` is the interface (:class:`TrialContext`,
:class:`Observation`, :class:`Agent`); this module knows every agent and how
to build it.  Each factory imports its agent lazily, so asking for ``pi``
never imports torch.
"""

from __future__ import annotations

from typing import Any, Callable

from squeezelab.agents.base import Agent


def _pi(cfg: Any, **kw: Any) -> Agent:
    from squeezelab.agents.pi import PIAgent
    a = PIAgent.from_config(cfg.agents.pi)
    a.p_init = cfg.protocol.p_init
    return a


def _constant(cfg: Any, speed: float | None = None, **kw: Any) -> Agent:
    from squeezelab.agents.constant import ConstantSpeedAgent
    c = cfg.agents.constant
    a = ConstantSpeedAgent(c.speed_mm_s if speed is None else speed)
    a.p_init = c.p_init
    return a


def _teleop(cfg: Any, **kw: Any) -> Agent:
    from squeezelab.agents.teleop import TeleopAgent
    a = TeleopAgent.from_config(cfg.agents.teleop)
    a.p_init = cfg.agents.teleop.p_init
    return a


def _manual(cfg: Any, **kw: Any) -> Agent:
    from squeezelab.agents.manual import ManualAgent
    return ManualAgent()


def _act(cfg: Any, checkpoint: Any = None, temporal_ensemble: float | None = None, **kw: Any) -> Agent:
    """The trained ACT policy; needs ``checkpoint`` (a checkpoint folder or file) and torch."""
    from squeezelab.config import ConfigError

    if checkpoint is None:
        raise ConfigError("agent 'act' needs a trained checkpoint: run `squeezelab eval --checkpoint CKPT`")
    from squeezelab.agents.act.policy import ACTAgent, agent_options

    a = cfg.agents.act
    coeff = a.temporal_ensemble_coeff if temporal_ensemble is None else temporal_ensemble
    agent = ACTAgent.from_checkpoint(checkpoint, **{**agent_options(a), "temporal_ensemble_coeff": coeff})
    agent.p_init = cfg.protocol.p_init
    return agent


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
