"""A policy slower than the control period: the real-time loop keeps its deadlines and counts overruns.

The ACT agent runs in the real control loop (:class:`squeezelab.loop.ControlLoop`)
on the simulated rig paced by the :class:`~squeezelab.clock.RealtimeClock`.  It
runs in the loop's worker thread (``runs_off_loop``), so the event loop -- and
with it every sensor -- keeps going while it computes.  Some of its steps are
made artificially slow (a sleep longer than two control periods).  Each step
whose answer is not there by its deadline holds the previous command and counts
as an overrun; the loop never skips or stretches a deadline.
"""

from __future__ import annotations

import math
import statistics
import time

import pytest

torch = pytest.importorskip("torch")

from squeezelab.agents.act.policy import ACTAgent  # noqa: E402
from squeezelab.clock import RealtimeClock  # noqa: E402
from squeezelab.config import load_config  # noqa: E402
from squeezelab.episodes import PHASE_REGULATE  # noqa: E402
from squeezelab.loop import ControlLoop, RunControl  # noqa: E402
from squeezelab.rig import build_rig  # noqa: E402
from squeezelab.safety import SafeGripper  # noqa: E402
from fakes.act import CAMERA  # noqa: E402  (fixtures act_data, act_ckpt: conftest.py)

SLOW_STEPS = (3, 9)        # agent calls that take SLOW_S extra
SLOW_S = 0.165             # 2.5 periods at 15 Hz: exactly one whole deadline is missed
STEPS = 16


class SlowACT(ACTAgent):
    """The trained ACT agent, with some steps artificially slow."""

    calls = 0

    def act(self, obs):
        u = super().act(obs)
        if self.calls in SLOW_STEPS:
            time.sleep(SLOW_S)
        self.calls += 1
        return u


class TickLog:
    """Stands in for the episode recorder: keeps each step's tick and the agent's answer."""

    def __init__(self) -> None:
        self.ticks: list[tuple[int, float, float]] = []
        self.answers: list[float] = []
        self.writer = self          # the loop asks ``recorder.writer.failed``
        self.failed = False

    def record(self, rec) -> None:
        self.ticks.append((rec.tick, rec.scheduled, rec.actual))
        self.answers.append(rec.agent_action)


@pytest.mark.realtime
async def test_slow_policy_keeps_deadlines_and_counts_overruns(act_ckpt):
    cfg = load_config(None, overrides={
        "rig.camera.height": CAMERA[0], "rig.camera.width": CAMERA[1], "rig.clock": "realtime"})
    agent = SlowACT(*_loaded(act_ckpt), threads=1)     # loading blocks: before the rig runs
    clock = RealtimeClock()
    rig = build_rig(cfg, clock, seed=0)
    await rig.connect()
    rig.start()
    try:
        await clock.sleep(0.3)                       # let every sensor publish once
        period = 1.0 / cfg.protocol.rate_hz
        gripper = SafeGripper(rig.gripper, cfg.safety, period)
        gripper.sync_target()
        loop = ControlLoop(rig, gripper, clock, RunControl())
        log = TickLog()
        ticker = clock.ticker(cfg.protocol.rate_hz)
        agent.reset(None)
        res = await loop.run(agent, ticker, phase=PHASE_REGULATE, t_origin=ticker.start, needs=("pressure",),
                             stop=lambda o: "timeout" if len(log.ticks) >= STEPS else None, recorder=log)
        # The sensors kept publishing while the policy computed (the default stale limits held).
        fresh_ages = [rig.pressure.pressure.latest().t, rig.tactile.forces.latest().t]
    finally:
        loop.worker.close()
        await rig.close()
    assert res.stop == "timeout", res
    idx = [t[0] for t in log.ticks]
    # no deadline was skipped: the loop was never frozen
    assert idx == list(range(idx[0], idx[0] + len(idx)))
    held = [i for i, a in enumerate(log.answers) if math.isnan(a)]
    # every step whose own answer was late counted as an overrun; those with no answer at all held
    assert len(held) == loop.held and ticker.overruns == clock.overruns >= len(held) > 0
    # the slow calls (and only they, plus the steps that found the worker still busy) held
    assert held and held[0] == SLOW_STEPS[0]
    assert all(any(0 <= i - s <= 3 for s in SLOW_STEPS) or i > SLOW_STEPS[1] for i in held)
    assert len(held) <= 2 * 4
    # deadlines stay on the original grid: start + index * period, never shifted
    for index, scheduled, actual in log.ticks:
        assert math.isclose(scheduled, ticker.start + index * period, abs_tol=1e-9)
        assert actual >= scheduled - 1e-6
    on_time = [a - s for (i, s, a) in log.ticks]
    assert statistics.median(on_time) < 0.25 * period
    assert max(fresh_ages) >= log.ticks[-1][2] - 0.25


def _loaded(path):
    from squeezelab.agents.act.checkpoint import load_checkpoint
    from squeezelab.agents.act.policy import model_from_checkpoint

    ck = load_checkpoint(path)
    return model_from_checkpoint(ck), ck.meta
