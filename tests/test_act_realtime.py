"""A policy slower than the control period: the real-time loop keeps its deadlines and counts overruns.

The ACT agent runs in the real control loop (:class:`squeezelab.loop.ControlLoop`)
on the simulated rig paced by the :class:`~squeezelab.clock.RealtimeClock`.
Some of its steps are made artificially slow (a sleep longer than two
control periods).  The loop must skip the deadlines it missed, count them as
overruns, and keep every later step on the original 15 Hz grid -- never
stretch the period.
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
from test_act_support import CAMERA, act_ckpt, act_data  # noqa: E402,F401  (act_ckpt needs act_data)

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
    """Stands in for the episode recorder: keeps each step's tick."""

    def __init__(self) -> None:
        self.ticks: list[tuple[int, float, float]] = []

    def record(self, rec) -> None:
        self.ticks.append((rec.tick, rec.scheduled, rec.actual))


async def test_slow_policy_keeps_deadlines_and_counts_overruns(act_ckpt):
    cfg = load_config(None, overrides={
        "rig.camera.height": CAMERA[0], "rig.camera.width": CAMERA[1], "rig.clock": "realtime",
        # the sim devices cannot publish while the agent blocks the event loop: no false staleness
        "rig.pressure.stale_after_s": 2.0, "rig.gripper.stale_after_s": 2.0, "rig.tactile.stale_after_s": 2.0,
        "rig.camera.stale_after_s": 2.0})
    clock = RealtimeClock()
    rig = build_rig(cfg, clock, seed=0)
    await rig.connect()
    rig.start()
    try:
        await clock.sleep(0.3)                       # let every sensor publish once
        agent = SlowACT(*_loaded(act_ckpt), threads=1)
        period = 1.0 / cfg.protocol.rate_hz
        gripper = SafeGripper(rig.gripper, cfg.safety, period)
        gripper.sync_target()
        loop = ControlLoop(rig, gripper, clock, RunControl())
        log = TickLog()
        ticker = clock.ticker(cfg.protocol.rate_hz)
        agent.reset(None)
        res = await loop.run(agent, ticker, phase=PHASE_REGULATE, t_origin=ticker.start,
                             stop=lambda o: "timeout" if len(log.ticks) >= STEPS else None, recorder=log)
    finally:
        await rig.close()
    assert res.stop == "timeout", res
    idx = [t[0] for t in log.ticks]
    gaps = [b - a - 1 for a, b in zip(idx, idx[1:])]
    # every missed deadline is counted, in the ticker and in the clock
    assert ticker.overruns == sum(gaps) == clock.overruns
    # each slow step (and only a slow step) missed deadlines: one on an idle machine
    # (2.5 periods), two if the machine is so loaded that the step ran past 3 periods
    assert [i for i, g in enumerate(gaps) if g] == list(SLOW_STEPS), gaps
    assert all(1 <= g <= 2 for g in gaps if g)
    # deadlines stay on the original grid: start + index * period, never shifted
    for index, scheduled, actual in log.ticks:
        assert math.isclose(scheduled, ticker.start + index * period, abs_tol=1e-9)
        assert actual >= scheduled - 1e-6
    # after a slow step the loop catches up at once (the late tick) and is back on time
    # by the next one: the run did not stretch -- its ticks span exactly (last index) periods
    on_time = [a - s for k, (i, s, a) in enumerate(log.ticks) if k - 1 not in SLOW_STEPS]
    assert statistics.median(on_time) < 0.25 * period
    span_indices = idx[-1] - idx[0]
    assert span_indices == len(idx) - 1 + sum(gaps)


def _loaded(path):
    from squeezelab.agents.act.checkpoint import load_checkpoint
    from squeezelab.agents.act.policy import model_from_checkpoint

    ck = load_checkpoint(path)
    return model_from_checkpoint(ck), ck.meta
