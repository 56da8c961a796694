"""Agents: pure decision makers.  ``reset(context)`` then ``act(observation) -> action``.

No agent does I/O or touches the clock; every one can be tested with plain
function calls.  The action is the relative gripper move in mm for this
control step (negative closes).  See :mod:`squeezelab.agents.base`.
"""

from squeezelab.agents.base import Agent, Observation, TrialContext, make_agent, AGENTS

__all__ = ["Agent", "Observation", "TrialContext", "make_agent", "AGENTS"]
