"""The bottle's physics: conservation, squeezing, yield, equalising, the head, the stream."""

from __future__ import annotations

import math

import numpy as np
import pytest

from squeezelab.config import SimConfig
from squeezelab.sim.randoms import Randoms
from squeezelab.sim.physics import BottleWorld, FlowLaw


def quiet_cfg(**bottle) -> SimConfig:
    """The default bottle without random disturbances (so each effect is seen alone)."""
    cfg = SimConfig()
    d = cfg.bottle.disturbances
    d.resistance_sigma = 0.0
    d.bubble_rate_hz = 0.0
    d.atmosphere_drift_pa = 0.0
    cfg.bottle.fill_jitter_g = 0.0
    for k, v in bottle.items():
        setattr(cfg.bottle, k, v)
    return cfg


def world(cfg: SimConfig | None = None) -> BottleWorld:
    return BottleWorld(cfg or quiet_cfg(), Randoms(np.random.default_rng(1)))


def grasp_and_invert(w: BottleWorld, t: float = 0.0) -> float:
    w.command_gripper(t, 64.5, 50.0)
    w.advance_to(t + 1.0)
    w.turn(t + 1.0, 2.0, inverted=True)
    w.advance_to(t + 8.0)
    return t + 8.0


def test_flow_law_has_a_yield_pressure_and_is_shear_thinning():
    law = FlowLaw(SimConfig().bottle)
    thr = law.p_threshold
    assert thr > 0
    assert law(thr - 1.0) == 0.0 and law(0.0) == 0.0 and law(-500.0) == 0.0
    q = [law(thr + x) for x in (300.0, 600.0, 1200.0, 2400.0)]
    assert all(a < b for a, b in zip(q, q[1:]))
    # Shear-thinning: doubling the excess pressure more than doubles the flow.
    assert q[3] / q[2] > 2.0
    # The tabulated inverse agrees with the forward law.
    assert law.pressure_for(q[2]) == pytest.approx(thr + 1200.0, rel=0.01)


def test_inverted_bottle_at_rest_shows_the_head_and_holds_its_liquid():
    w = world()
    t = grasp_and_invert(w)
    expected = w.rho * 1000 * 9.81 * (w.free_liquid_ml * 1e3 / w.area_mm2) / 1000
    assert w.head_pa() == pytest.approx(expected, rel=0.02)
    # A full bottle's head exceeds the yield pressure: it drips until the air above
    # has expanded enough; the pressure at the opening then sits between the two.
    gauge = w.p_open - w.p_atm
    assert w.flow_law.p_threshold < gauge < expected
    assert w.p_air < w.p_atm
    before = w.liquid_ml
    w.advance_to(t + 10.0)
    assert 0.0 <= before - w.liquid_ml < 3.0      # a slow drip, never pouring out at rest


def test_squeezing_raises_pressure_monotonically():
    w = world()
    t = grasp_and_invert(w)
    pressures = []
    for k, width in enumerate((62.0, 60.0, 58.0, 56.0)):
        w.command_gripper(t, width, 50.0)
        t += 0.3
        w.advance_to(t)
        pressures.append(w.p_air)
    assert all(a < b for a, b in zip(pressures, pressures[1:]))
    # Gas law: P * V_air is the amount of air (nothing escapes while sealed).
    assert w.p_air * w.v_air == pytest.approx(w.air, rel=1e-6)


def test_no_flow_below_the_yield_pressure():
    # A thin column (little liquid) cannot reach the yield pressure by itself.
    cfg = quiet_cfg(fill_g=40.0)
    w = world(cfg)
    t = grasp_and_invert(w)
    assert w.p_open - w.p_atm < w.flow_law.p_threshold
    before, dispensed = w.liquid_ml, w.dispensed_g
    w.advance_to(t + 20.0)
    assert w.flow_ml_s == 0.0
    assert w.liquid_ml == before and w.dispensed_g == dispensed


def test_mass_is_conserved_through_squeezing_and_falling():
    w = world()
    start = w.liquid_g
    t = grasp_and_invert(w)
    for k in range(60):
        w.command_gripper(t, 62.0 - 0.25 * k, 50.0)
        t += 0.25
        w.advance_to(t)
    assert w.dispensed_g > 5.0
    assert w.liquid_g + w.dispensed_g == pytest.approx(start, abs=1e-6)
    in_flight = sum(g for _, g in w.falling)
    assert w.pan_g + in_flight == pytest.approx(w.dispensed_g, abs=1e-6)
    w.advance_to(t + 2.0)        # everything in flight lands
    assert not w.falling or w.flow_ml_s > 0


def test_upright_equalises_with_the_atmosphere_and_stops_the_flow():
    w = world()
    t = grasp_and_invert(w)
    w.command_gripper(t, 54.0, 50.0)
    w.advance_to(t + 2.0)
    assert w.p_air - w.p_atm > 500
    w.turn(t + 2.0, 2.0, inverted=False)
    w.advance_to(t + 6.0)
    assert abs(w.p_air - w.p_atm) < 5.0
    assert w.flow_ml_s == 0.0
    # Releasing the squeeze upright draws air in: the pressure recovers, no vacuum stays.
    w.command_gripper(t + 6.0, 64.5, 50.0)
    w.advance_to(t + 9.0)
    assert abs(w.p_air - w.p_atm) < 5.0


def test_head_falls_as_the_bottle_empties_and_vanishes_upright():
    heads = []
    for fill in (250.0, 150.0, 60.0):
        w = world(quiet_cfg(fill_g=fill))
        grasp_and_invert(w)
        heads.append(w.p_open - w.p_atm)
    assert heads[0] > heads[1] > heads[2] > 0
    w = world()
    w.command_gripper(0.0, 64.5, 50.0)
    w.advance_to(3.0)
    assert abs(w.p_open - w.p_atm) < 1.0          # upright: the sensor is in the air


def test_the_stream_reaches_the_scale_late():
    w = world()
    t = grasp_and_invert(w)
    w.command_gripper(t, 55.0, 50.0)
    t0 = None
    for k in range(400):
        t += 0.01
        w.advance_to(t)
        if t0 is None and w.flow_ml_s > 0.5:
            t0 = t
    assert t0 is not None
    # The first liquid of the stream needs sqrt(2 h / g) to fall.
    assert w.fall_s == pytest.approx(math.sqrt(2 * w.b.drop_height_m / 9.81))


def test_bubbles_and_resistance_fluctuation_are_reproducible_under_a_seed():
    cfg = SimConfig()
    runs = []
    for _ in range(2):
        w = BottleWorld(cfg, Randoms(np.random.default_rng(7)))
        t = grasp_and_invert(w)
        w.command_gripper(t, 54.0, 50.0)
        w.advance_to(t + 20.0)
        runs.append((w.liquid_ml, w.bubbles, w.p_open))
    assert runs[0] == runs[1]
