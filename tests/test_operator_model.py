"""The simulated teleoperator: deterministic under a seed, alternating zero/high starts,
reacting to the stream it sees (late and noisily), releasing when the bottle turns upright.

The model is driven here by a tiny stand-in for the bottle: the flow follows the
trigger through a short lag, so a run of several trials takes milliseconds.
"""

from __future__ import annotations

import numpy as np
import pytest

from squeezelab.config import OperatorModelConfig, load_config
from squeezelab.sim.operator import OperatorModel

DT = 0.01


class Plant:
    """The simulated bottle, linearised: squeezing (trigger beyond 0.011 of slack) raises the
    pressure by ~27 kPa per unit of trigger, the outflow lowers it by ~350 Pa per gram,
    and the flow is ~1.6 g/s per kPa -- so a constant trigger lets the stream die out.
    The robot holds the bottle inverted during the given windows."""

    def __init__(self, inverted_windows: list[tuple[float, float]]) -> None:
        self.windows = inverted_windows
        self.t = 0.0
        self.gauge = 0.0
        self.flow = 0.0
        self._squeeze = 0.0

    def inverted(self) -> bool:
        return any(a <= self.t < b for a, b in self.windows)

    def step(self, trigger: float) -> None:
        squeeze = max(0.0, trigger - 0.011)
        if not self.inverted():
            self.gauge, self.flow, self._squeeze = 0.0, 0.0, squeeze
            return
        self.gauge += 26_600.0 * (squeeze - self._squeeze) - 350.0 * self.flow * DT
        self._squeeze = squeeze
        self.flow = 1.6e-3 * max(0.0, self.gauge)


def drive(cfg: OperatorModelConfig, seed: int, windows: list[tuple[float, float]], until: float):
    plant = Plant(windows)
    model = OperatorModel(cfg, np.random.default_rng(seed), flow=lambda: plant.flow, inverted=plant.inverted)
    ts, trig, flow = [], [], []
    for k in range(int(until / DT)):
        plant.t = k * DT
        v = model(plant.t)
        plant.step(v)
        ts.append(plant.t)
        trig.append(v)
        flow.append(plant.flow)
    return model, np.array(ts), np.array(trig), np.array(flow)


# Four trials of 20 s, each after the bottle was turned upside down.
WINDOWS = [(1.0, 25.0), (30.0, 54.0), (59.0, 83.0), (88.0, 112.0)]


@pytest.fixture
def cfg() -> OperatorModelConfig:
    return load_config(None).sim.operator


def test_same_seed_same_operator(cfg: OperatorModelConfig) -> None:
    _, _, a, _ = drive(cfg, 7, WINDOWS, 115.0)
    _, _, b, _ = drive(cfg, 7, WINDOWS, 115.0)
    _, _, c, _ = drive(cfg, 8, WINDOWS, 115.0)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_starts_alternate_zero_high(cfg: OperatorModelConfig) -> None:
    model, *_ = drive(cfg, 1, WINDOWS, 115.0)
    assert model.modes == ["zero", "high", "zero", "high"]
    other = cfg.model_copy(update={"first_start": "high"})
    model, *_ = drive(other, 1, WINDOWS, 115.0)
    assert model.modes == ["high", "zero", "high", "zero"]


def test_zero_start_rises_high_start_overshoots_then_both_settle(cfg: OperatorModelConfig) -> None:
    model, t, trig, flow = drive(cfg, 3, WINDOWS, 115.0)
    for (a, b), mode in zip(WINDOWS, model.modes):
        start = a + cfg.start_after_s
        early = (t >= start - 1.0) & (t < start + 3.0)
        late = (t >= start + 8.0) & (t < b)
        settled = np.median(flow[late])
        # Whatever the start, the operator settles near the lowest constant stream (~1 g/s).
        assert 0.6 < settled < 1.6, (mode, settled)
        if mode == "zero":
            assert flow[early].max() < 1.5 * settled
        else:
            assert flow[early].max() > cfg.high_factor * 0.8 * settled
        # Corrections are intermittent: the finger moves in discrete steps, not smoothly all the time.
        assert np.ptp(trig[late]) > 0.0


def test_waits_before_starting_and_releases_when_upright(cfg: OperatorModelConfig) -> None:
    _, t, trig, _ = drive(cfg, 5, WINDOWS[:1], 40.0)
    a, b = WINDOWS[0]
    waiting = (t >= a) & (t < a + cfg.start_after_s - 3 * cfg.start_jitter_s)
    assert np.all(trig[t < a] == 0.0) and np.all(trig[waiting] == 0.0)
    assert trig[(t > a + 8) & (t < b)].min() > 0.02
    assert trig[(t > b + 1.5) & (t < b + 5)].max() < 0.005      # let go once the bottle is upright


def test_sees_the_stream_late_and_noisily(cfg: OperatorModelConfig) -> None:
    """Judged flow = the flow a perception delay ago, times a log-normal error."""
    exact = cfg.model_copy(update={"judge_sd": 0.0, "delay_jitter_s": 0.0, "delay_s": 0.5})
    seen = {"t": 0.0}
    model = OperatorModel(exact, np.random.default_rng(0), flow=lambda: seen["t"], inverted=lambda: False)
    for k in range(200):               # the flow ramps 1 g/s per second
        seen["t"] = k * DT
        model(k * DT)
    assert model._judge(199 * DT) == pytest.approx(199 * DT - 0.5, abs=DT)
    noisy = OperatorModel(cfg.model_copy(update={"judge_sd": 0.3}), np.random.default_rng(0),
                          flow=lambda: 1.0, inverted=lambda: False)
    noisy(0.0)
    judged = np.array([noisy._judge(1.0) for _ in range(2000)])
    assert np.std(np.log(judged)) == pytest.approx(0.3, rel=0.1)
    assert np.median(judged) == pytest.approx(1.0, rel=0.05)


def test_a_bottle_turned_back_at_once_is_not_a_trial(cfg: OperatorModelConfig) -> None:
    # Inverted just long enough to start squeezing (an empty bottle goes back upright): no trial.
    short = (1.0, 1.0 + cfg.start_after_s + cfg.min_trial_s / 2)
    model, t, trig, _ = drive(cfg.model_copy(update={"start_jitter_s": 0.0}), 2, [short] + WINDOWS[1:3], 85.0)
    assert trig[(t >= short[0]) & (t < short[1])].max() > 0.0      # it did start squeezing ...
    assert model.modes == ["zero", "high"]                          # ... but the alternation ignores it
