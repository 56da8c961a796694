"""Agents: pure decision makers.  ``reset(context)`` then ``act(observation) -> action``.

No agent does I/O or touches the clock; every one can be tested with plain
function calls.  The action is the relative gripper move in mm for this
control step (negative closes).  The interface is :mod:`squeezelab.agents.base`;
:mod:`squeezelab.agents.registry` builds an agent from its name.
"""

from squeezelab.agents.base import Agent, Observation, TrialContext
from squeezelab.agents.registry import AGENTS, make_agent

__all__ = ["Agent", "Observation", "TrialContext", "make_agent", "AGENTS"]
