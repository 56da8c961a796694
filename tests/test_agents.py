"""The PI law against hand-computed steps, the constant-speed agent, the safety layer."""

from __future__ import annotations

import math

import numpy as np
import pytest

from squeezelab.agents.base import Observation, TrialContext
from squeezelab.agents.registry import make_agent
from squeezelab.agents.constant import ConstantSpeedAgent
from squeezelab.agents.pi import PIAgent
from squeezelab.config import Config, SafetyConfig
from squeezelab.devices import Gripper
from squeezelab.safety import SafeGripper, UnsafeAction
from squeezelab.clock import VirtualClock

CTX = TrialContext(trial=0, bottle=0, p_rest=101_000.0, p_init=101_500.0, control_period=1 / 15,
                   w_min=20.0, w_grasp=64.5)


def obs(pressure: float) -> Observation:
    return Observation(t=0.0, width=50.0, tactile=np.zeros((4, 3), np.float32), pressure=pressure)


def test_pi_law_matches_hand_computed_steps():
    kp, ki, alpha = 2e-4, 3e-3, 0.9
    agent = PIAgent(kp, ki, alpha, setpoint_offset=1200.0)
    agent.reset(CTX)
    ts = 1 / 15
    setpoint = 101_000.0 + 1200.0
    assert agent.setpoint == setpoint
    # e = P - setpoint: -200, -100, +50 Pa
    e1, e2, e3 = -200.0, -100.0, 50.0
    i1 = ki * ts * e1                       # alpha * 0 + Ki Ts e
    i2 = alpha * i1 + ki * ts * e2
    i3 = alpha * i2 + ki * ts * e3
    u = [agent.act(obs(setpoint + e)) for e in (e1, e2, e3)]
    assert u[0] == pytest.approx(kp * e1 + i1)          # -0.04 - 0.04 = -0.08 mm
    assert u[0] == pytest.approx(-0.08)
    assert u[1] == pytest.approx(kp * e2 + i2)
    assert u[2] == pytest.approx(kp * e3 + i3)
    # Too little pressure closes the gripper (negative move), too much opens it.
    assert u[0] < 0 and u[1] < 0


def test_pi_reset_clears_the_integral_and_takes_the_new_rest_pressure():
    agent = PIAgent(1e-4, 1e-3, 0.95, 1200.0)
    agent.reset(CTX)
    agent.act(obs(100_000.0))
    assert agent.integral != 0.0
    agent.reset(TrialContext(**{**CTX.__dict__, "p_rest": 99_000.0}) if hasattr(CTX, "__dict__") else
                TrialContext(trial=1, bottle=0, p_rest=99_000.0, p_init=99_000.0, control_period=1 / 15,
                             w_min=20.0, w_grasp=64.5))
    assert agent.integral == 0.0 and agent.setpoint == 99_000.0 + 1200.0


def test_constant_agent_closes_at_its_speed():
    agent = ConstantSpeedAgent(0.6)
    agent.reset(CTX)
    assert agent.act(obs(0.0)) == pytest.approx(-0.6 / 15)
    with pytest.raises(ValueError):
        ConstantSpeedAgent(math.nan)


def test_agents_are_built_from_the_config():
    cfg = Config()
    pi = make_agent("pi", cfg)
    assert isinstance(pi, PIAgent) and pi.kp == cfg.agents.pi.kp_mm_pa and pi.privileged
    const = make_agent("constant", cfg, speed=1.1)
    assert const.speed == 1.1 and not const.privileged
    with pytest.raises(ValueError, match="unknown agent"):
        make_agent("nope", cfg)


class RecordingGripper(Gripper):
    driver = "test"

    def __init__(self) -> None:
        super().__init__(VirtualClock())
        self.sent: list[tuple[float, float]] = []
        self.max_width = 80.0
        self.width.publish(50.0, 0.0)

    async def command(self, width_mm: float, speed_mm_s: float) -> None:
        self.sent.append((width_mm, speed_mm_s))

    async def stop(self) -> None:
        pass


async def test_safe_gripper_limits_every_move():
    g = RecordingGripper()
    safe = SafeGripper(g, SafetyConfig(w_min_mm=20.0, max_step_mm=0.5, max_speed_mm_s=20.0), 1 / 15)
    m = await safe.step(-3.0)                         # asks for 3 mm in one cycle
    assert m.applied == pytest.approx(-0.5) and m.limited and m.target == pytest.approx(49.5)
    assert g.sent[-1][0] == pytest.approx(49.5) and g.sent[-1][1] <= 20.0
    safe.target = 20.2
    m = await safe.step(-0.5)                         # W_min holds whatever the agent says
    assert m.target == pytest.approx(20.0) and m.applied == pytest.approx(-0.2)
    m = await safe.step(-0.5)
    assert m.applied == 0.0 and m.target == 20.0
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(UnsafeAction):
            await safe.step(bad)
    assert g.sent[-1][0] >= 20.0
