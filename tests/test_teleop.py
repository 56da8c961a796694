"""The teleop agent: trigger -> opening -> relative move, the safety limits on it, and a
short teleop collection on the simulated rig with the operator model."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from squeezelab.agents.base import Observation, TrialContext
from squeezelab.agents.registry import AGENTS, make_agent
from squeezelab.agents.teleop import TeleopAgent
from squeezelab.clock import VirtualClock
from squeezelab.cli import main
from squeezelab.config import load_config
from squeezelab.devices import Gripper
from squeezelab.episodes import COMMAND_WIDTH, TRIGGER, read_episode
from squeezelab.safety import SafeGripper
from squeezelab.session import run_collection
from squeezelab.sim.operator import OperatorTrigger

NO_FORCES = np.zeros((4, 3), np.float32)


def _ctx(w_grasp: float = 64.5, w_min: float = 20.0) -> TrialContext:
    return TrialContext(trial=0, bottle=0, p_rest=101_600.0, p_init=101_600.0, control_period=1 / 15,
                        w_min=w_min, w_grasp=w_grasp)


def _obs(trigger: float | None, command: float | None, width: float = 60.0) -> Observation:
    return Observation(t=0.0, width=width, tactile=NO_FORCES, pressure=101_600.0, trigger=trigger,
                       command_width=command)


@pytest.fixture
def agent() -> TeleopAgent:
    a = TeleopAgent()
    a.reset(_ctx())
    return a


# ---------------------------------------------------------------------------
# The mapping, by hand: target = 64.5 - trigger * (64.5 - 20) = 64.5 - 44.5 * trigger
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("trigger, command, move", [
    (0.0, 64.5, 0.0),           # released, at the loose grasp: stay
    (1.0, 64.5, -44.5),         # fully squeezed from the grasp: all the way to W_min
    (0.5, 50.0, -7.75),         # target 42.25
    (0.25, 40.0, 13.375),       # target 53.375: easing off opens
    (0.1, 60.05, 0.0),          # target 60.05 exactly
])
def test_trigger_to_relative_move(agent: TeleopAgent, trigger: float, command: float, move: float) -> None:
    assert agent.act(_obs(trigger, command)) == pytest.approx(move, abs=1e-9)


def test_targets_and_clipping(agent: TeleopAgent) -> None:
    assert agent.target(0.0) == pytest.approx(64.5)
    assert agent.target(1.0) == pytest.approx(20.0)
    assert agent.target(0.3) == pytest.approx(64.5 - 13.35)
    assert agent.target(1.7) == pytest.approx(20.0)     # a trigger reading past its end is clipped
    assert agent.target(-0.2) == pytest.approx(64.5)


def test_moves_from_the_commanded_opening_not_the_measured_one(agent: TeleopAgent) -> None:
    # Measured 58 mm while the command is 62 mm: the move is relative to the command.
    assert agent.act(_obs(0.0, 62.0, width=58.0)) == pytest.approx(2.5)
    # Without a command yet, the measured opening is the reference.
    assert agent.act(_obs(0.0, None, width=58.0)) == pytest.approx(6.5)


def test_the_context_sets_the_ends() -> None:
    a = TeleopAgent()
    a.reset(_ctx(w_grasp=70.0, w_min=30.0))
    assert a.act(_obs(0.5, 70.0)) == pytest.approx(-20.0)


def test_clear_errors(agent: TeleopAgent) -> None:
    with pytest.raises(ValueError, match="no trigger reading"):
        agent.act(_obs(None, 60.0))
    with pytest.raises(ValueError, match="no trigger reading"):
        agent.act(_obs(math.nan, 60.0))
    with pytest.raises(ValueError, match="reset"):
        TeleopAgent().act(_obs(0.2, 60.0))
    with pytest.raises(ValueError, match="wider than W_min"):
        TeleopAgent().reset(_ctx(w_grasp=20.0, w_min=20.0))


def test_agent_is_pure(agent: TeleopAgent) -> None:
    """The same observation gives the same move, however often it is asked."""
    o = _obs(0.4, 55.0)
    assert [agent.act(o) for _ in range(3)] == [agent.act(o)] * 3


def test_registry_and_config_defaults() -> None:
    cfg = load_config(None)
    assert "teleop" in AGENTS
    a = make_agent("teleop", cfg)
    assert isinstance(a, TeleopAgent) and a.name == "teleop" and not a.privileged
    assert cfg.agents.teleop.p_init == "rest"       # the operator starts every trial, not the protocol
    assert cfg.rig.trigger.driver == "sim-operator" and cfg.rig.trigger.WHO == "model"   # the operator model squeezes


# ---------------------------------------------------------------------------
# The safety limits apply to the teleop move as to any agent's
# ---------------------------------------------------------------------------


class _Gripper(Gripper):
    def __init__(self, clock: VirtualClock, width: float) -> None:
        super().__init__(clock)
        self.width.publish(width, 0.0)
        self.sent: list[float] = []

    async def command(self, width_mm: float, speed_mm_s: float) -> None:
        self.sent.append(width_mm)

    async def stop(self) -> None:
        return None


def test_safe_gripper_limits_the_teleop_move(agent: TeleopAgent) -> None:
    cfg = load_config(None)
    clock = VirtualClock()

    async def go() -> tuple[list[float], list[float]]:
        g = _Gripper(clock, 64.5)
        safe = SafeGripper(g, cfg.safety, 1 / 15)
        safe.sync_target()
        applied = []
        for _ in range(3):   # trigger yanked to the end: at most max_step_mm per step
            m = await safe.step(agent.act(_obs(1.0, safe.target)))
            applied.append(m.applied)
        safe.target = 20.2   # near W_min, a full squeeze stops at W_min
        m = await safe.step(agent.act(_obs(1.0, safe.target)))
        applied.append(m.applied)
        return applied, g.sent

    applied, sent = asyncio.run(go())
    step = cfg.safety.max_step_mm
    assert applied[:3] == pytest.approx([-step] * 3)
    assert sent[:3] == pytest.approx([64.5 - step, 64.5 - 2 * step, 64.5 - 3 * step])
    assert applied[3] == pytest.approx(-0.2)
    assert sent[3] == pytest.approx(20.0)


# ---------------------------------------------------------------------------
# Teleop trials on the simulated rig, squeezed by the operator model
# ---------------------------------------------------------------------------


def test_teleop_collection_with_the_operator_model(tmp_path: Path) -> None:
    cfg = load_config(None, overrides={"rig.camera": {"driver": "none"}})
    agent = make_agent("teleop", cfg)
    models = []

    def setup(rig) -> None:
        assert isinstance(rig.trigger, OperatorTrigger)       # the rig's trigger driver is who squeezes
        models.append(rig.trigger.model)

    outcome = asyncio.run(run_collection(
        cfg, agent, tmp_path, trials=2, bottles=None, live=False, agent_attrs={"operator": "model"},
        needs_trigger=True, setup=setup))
    results = outcome.status.results
    assert [r.stop_reason for r in results] == ["scale", "scale"]
    assert models[0].modes == ["zero", "high"]
    peaks = []
    for r in results:
        with h5py.File(r.file, "r") as f:
            assert f.attrs["agent"] == "teleop" and f.attrs["operator"] == "model"
            assert f.attrs["p_init"] == f.attrs["p_rest"]           # no automatic squeeze to P_init
            t = f["time"][...]
            trig = f[TRIGGER][...].astype(np.float64)
            cmd = f[COMMAND_WIDTH][...].astype(np.float64)
            assert len(trig) == len(t) > 100 and np.all((trig >= 0) & (trig <= 1))
            # Every step's command is the trigger's target, unless the safety limit held it back.
            target = 64.5 - 44.5 * trig
            follows = np.abs(cmd - target) < 1e-3
            assert follows.mean() > 0.9
            assert np.all(np.abs(np.diff(cmd)) <= cfg.safety.max_step_mm + 1e-4)
            gauge = f["observations/pressure"][...] - f.attrs["p_rest"]
            peaks.append(gauge[t < 3.0].max() / np.median(gauge[(t > 5.0) & (t < 15.0)]))
            assert trig[t < 0.3].max() < 0.05                        # the operator starts from a released trigger
        ep = read_episode(r.file)
        assert ep.qpos is not None and ep.action is not None
    # From zero flow the pressure rises to its working level; from high flow it overshoots it first.
    assert peaks[0] < 1.3 < 1.5 < peaks[1]


PAPER = Path(__file__).resolve().parents[1] / "data" / "rigs" / "paper.toml"


def test_the_trigger_driver_is_who_squeezes(tmp_path: Path) -> None:
    """Nobody on the `sim` trigger: it stays released and the gripper stays at the grasp."""
    cfg = load_config(None, sets=["rig.trigger.driver=sim", "rig.camera.driver=none", "protocol.max_duration_s=3"])
    assert cfg.rig.trigger.WHO == "nobody" and not cfg.rig.realtime
    outcome = asyncio.run(run_collection(cfg, make_agent("teleop", cfg), tmp_path, trials=1, bottles=None, live=False,
                                         needs_trigger=True))
    (r,) = outcome.status.results
    with h5py.File(r.file, "r") as f:
        assert np.all(f[TRIGGER][...] == 0.0)
        assert np.allclose(f[COMMAND_WIDTH][...], cfg.grasp_width_mm)
    assert r.stop_reason == "timeout"


def test_cli_rejects_misplaced_options(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = str(tmp_path / "x")
    assert main(["collect", "--agent", "pi", "--operator", "model", "--out", out]) == 2
    assert "--operator is for --agent teleop" in capsys.readouterr().err
    assert main(["collect", "--agent", "teleop", "--operator", "joystick", "--out", out]) == 2
    assert "unknown operator" in capsys.readouterr().err
    assert main(["collect", "--agent", "teleop", "--out", out, "--set", "rig.trigger.driver=none"]) == 2
    err = capsys.readouterr().err
    assert "needs a trigger" in err and err.strip().count("\n") == 0          # one line
    # --operator picks the simulated trigger's driver; on a real trigger it is a mistake.
    assert main(["collect", "--agent", "teleop", "--operator", "model", "--config", str(PAPER), "--out", out]) == 2
    assert "the real 'gello'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
