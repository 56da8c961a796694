"""The settle-time rule of `squeezelab tune` (choose_settle) on synthetic rest-pressure records."""

from __future__ import annotations

import math

import numpy as np
import pytest

from squeezelab.tune import choose_settle, settle_drift

RATE = 100.0          # the pressure sensor's readings per second


def _record(fn, t_end: float = 15.5, noise: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, t_end, 1.0 / RATE)
    return t, fn(t) + np.random.default_rng(seed).normal(0.0, noise, len(t))


def test_an_exponential_drip_is_waited_for_until_its_drift_is_within_the_tolerance():
    # P = P_inf + A exp(-t / tau): from S the reading still falls A e^(-S/tau) (1 - e^(-H/tau))
    # within the horizon H; the rule waits until that is the tolerance.
    p_inf, amp, tau, horizon, tol = 101_500.0, 600.0, 2.0, 5.0, 20.0
    def fn(t):
        return p_inf + amp * np.exp(-t / tau)

    # The protocol reads the mean over [S, S + 0.5]: its drift is that of the window's mean.
    mean_factor = tau / 0.5 * (1 - math.exp(-0.5 / tau))
    expect = tau * math.log(amp * mean_factor * (1 - math.exp(-horizon / tau)) / tol)
    t, p = _record(fn)
    c = choose_settle(t, p, tol, s_min=3.0, s_max=15.0, horizon_s=horizon, average_s=0.5)
    assert not c.capped
    assert c.settle_s == pytest.approx(expect, abs=0.26)          # the rule's 0.25 s grid
    # With the sensor's 20 Pa noise the largest deviation of the later means carries a few Pa of
    # noise: the rule waits a little longer, never less.
    t, p = _record(fn, noise=20.0)
    c = choose_settle(t, p, tol, s_min=3.0, s_max=15.0, horizon_s=horizon, average_s=0.5)
    assert not c.capped
    assert expect - 0.26 <= c.settle_s <= expect + 1.5
    assert c.drift_pa <= tol
    assert c.p_rest == pytest.approx(fn(c.settle_s + 0.25), abs=10.0)
    # A looser tolerance waits less, a tighter one longer.
    assert choose_settle(t, p, 60.0, s_min=3.0, s_max=15.0).settle_s < c.settle_s
    assert choose_settle(t, p, 10.0, s_min=3.0, s_max=15.0).settle_s > c.settle_s


def test_a_settled_record_keeps_the_configured_time_and_a_slow_one_hits_the_bound():
    t, p = _record(lambda t: np.full_like(t, 101_600.0), noise=20.0)
    c = choose_settle(t, p, 20.0, s_min=3.0, s_max=15.0)
    assert c.settle_s == 3.0 and not c.capped
    # A slow power-law drip (a yield-stress liquid): still 40 Pa per 5 s at the end of the record.
    t, p = _record(lambda t: 101_500.0 + 2000.0 / (1.0 + t) ** 0.8, noise=20.0)
    c = choose_settle(t, p, 20.0, s_min=3.0, s_max=15.0)
    assert c.capped and c.settle_s == 15.0
    assert c.drift_pa > 20.0
    assert c.peak_pa > c.p_rest > c.end_pa - 10.0


def test_a_rising_head_is_not_taken_for_settled():
    # The liquid runs down to the cap (the head rises, tau 1.5 s) and then drips back: the turning
    # point has no slope but is not settled.
    def fn(t):
        return 101_300.0 + 900.0 * (1 - np.exp(-t / 1.5)) - 700.0 * (1 - np.exp(-t / 4.0))
    t, p = _record(fn)
    c = choose_settle(t, p, 20.0, s_min=1.0, s_max=15.0)
    peak_t = t[np.argmax(p)]
    assert c.settle_s > peak_t + 2.0
    assert settle_drift(t, p, float(peak_t), 5.0, 0.5) > 100.0


def test_the_drift_beyond_the_record_is_carried_on_at_its_last_slope():
    # A steady fall of 10 Pa/s: over a 5 s horizon 50 Pa, also where the record ends inside it.
    t, p = _record(lambda t: 101_500.0 - 10.0 * t, t_end=15.5)
    assert settle_drift(t, p, 5.0, 5.0, 0.5) == pytest.approx(50.0, abs=3.0)
    assert settle_drift(t, p, 13.0, 5.0, 0.5) == pytest.approx(50.0, abs=3.0)


def test_refinement_feeds_the_starved_last_trials_as_far_as_the_median_allows():
    from squeezelab.tune import Validation, refine_offset

    # Flows Q = c (head + offset)^3: most of the bottle rests at a 350 Pa head, its last trial at
    # 120 Pa (the column below the pressure the liquid drips down to).
    heads = [350.0] * 9 + [120.0]
    c = 1.2 / (350.0 + 360.0) ** 3
    flows = [c * (h + 360.0) ** 3 for h in heads]
    v = Validation("x", [30.0] * 10, flows, ["scale"] * 9 + ["timeout"], [True] * 10, 1, 0.0,
                   heads=heads, offsets=[360.0] * 10)
    assert refine_offset(v, 3.0, 1.2) == pytest.approx(360.0, rel=1e-3)
    # The last trial needs 0.54 g/s: (120 + o) = 710 (0.54 / 1.2)^(1/3) -> o = 422 Pa, which puts
    # the median at 1.2 (772 / 710)^3 = 1.54 g/s: above the 1.15 x cap, so the cap decides.
    cap = (350.0 + 360.0) * 1.15 ** (1 / 3) - 350.0
    off = refine_offset(v, 3.0, 1.2, min_flow=0.54, max_median=1.15 * 1.2)
    assert off == pytest.approx(cap, rel=1e-3)
    # A looser cap lets it feed the last trial fully.
    need = (120.0 + 360.0) * (0.54 / flows[-1]) ** (1 / 3) - 120.0
    assert refine_offset(v, 3.0, 1.2, min_flow=0.54, max_median=2.0 * 1.2) == pytest.approx(need, rel=1e-3)


def test_a_yield_stress_bottle_waits_for_the_drip_and_meets_the_flow(tmp_path):
    # Ketchup drips slowly down to its yield pressure after inverting: the tune records it, waits
    # longer than the paper's 3 s, writes the settle time into the config, and the median flow
    # lands within 25 % of the target (at 3 s it was 2.5 g/s).
    from squeezelab.config import load_config
    from squeezelab.tune import tune

    cfg = load_config(None, sets=["sim.bottle.preset=ketchup-500", "rig.camera.driver=none"])
    r = tune(cfg, workdir=tmp_path)
    i = r.ident
    assert i.settle is not None and i.probe_s <= 16.0 and i.rig_seconds <= 45.5
    assert cfg.protocol.settle_s < i.settle.settle_s <= 15.0
    assert r.tuned.protocol.settle_s == pytest.approx(i.settle.settle_s)
    assert i.settle.peak_pa - i.settle.p_rest > 100.0          # it did drip
    assert i.column_pa > i.head_pa                               # the drip was weighed
    v = r.validation.summary()
    assert abs(v["flow_median"] - 1.2) <= 0.25 * 1.2
    assert v["sigma_mean"] <= 35.0 and v["bottles_empty"] == 1
    # Every trial but the bottle's last (a head below the yield pressure: docs/tuning.md) on the scale.
    assert v["on_scale"] >= v["trials"] - 1
    # The validation read P_rest as the config says: later than the identification's own 3 s.
    assert np.median(r.validation.heads[:8]) < i.settle.peak_pa - i.p_upright - 100.0


def test_the_flow_law_of_a_validation_gives_its_exponent_and_the_starving_head():
    from squeezelab.tune import Validation, refill_threshold_for_flow, validation_exponent

    # Q = c (head + offset)^4 over a bottle whose heads fall from 400 to 100 Pa at a 400 Pa offset.
    heads = [400.0, 390.0, 380.0, 360.0, 330.0, 280.0, 220.0, 160.0, 100.0]
    c = 1.2 / 790.0 ** 4
    flows = [c * (h + 400.0) ** 4 for h in heads]
    stops = ["scale" if q >= 0.42 else "timeout" for q in flows]
    v = Validation("x", [30.0] * 9, flows, stops, [True] * 9, 1, 0.0, heads=heads, offsets=[400.0] * 9)
    assert validation_exponent(v, 1.2) == pytest.approx(4.0, rel=1e-6)
    # 0.54 g/s needs a gauge of 790 (0.54 / 1.2)^(1/4) = 647 Pa: a head of 247 Pa at this offset
    # (log flow interpolated between the trials at 220 and 280 Pa: within a few Pa).
    h_min = refill_threshold_for_flow(v, 0.54)
    assert h_min == pytest.approx(790.0 * (0.54 / 1.2) ** 0.25 - 400.0, abs=3.0)
    # Nothing starves: no threshold.
    assert math.isnan(refill_threshold_for_flow(v, 0.01))
    # Too few trials near the target for an exponent.
    few = Validation("x", [30.0] * 3, flows[:3], stops[:3], [True] * 3, 1, 0.0, heads=heads[:3],
                     offsets=[400.0] * 3)
    assert math.isnan(validation_exponent(few, 1.2))


def test_the_refill_rule_ends_the_bottle_before_a_starved_trial(tmp_path, capsys):
    from squeezelab.cli import main
    from squeezelab.config import load_config

    out = tmp_path / "ketchup.toml"
    assert main(["tune", "--set", "sim.bottle.preset=ketchup-500", "--out", str(out)]) == 0   # on by default
    text = capsys.readouterr().out
    cfg = load_config(out)
    # The bottle's last trial (a column below the yield pressure) would starve at the tuned offset:
    # the refill check now stops above its head, and every target is met on the validation.
    assert cfg.protocol.empty_threshold_pa > 150.0 and cfg.protocol.settle_s > 3.0
    assert "refill check: empty below" in text and "refill check at" in text
    checks = [ln for ln in text.splitlines() if ln.strip().startswith(("ok", "missed"))]
    assert len(checks) == 4 and all(ln.strip().startswith("ok") for ln in checks), checks
