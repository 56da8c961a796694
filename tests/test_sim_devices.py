"""The simulated devices: what the camera and the fingertip show carries the state of the bottle."""

from __future__ import annotations


import numpy as np
import pytest

from squeezelab.clock import VirtualClock
from squeezelab.config import load_config
from squeezelab.sim.devices import SimPressure, SimScale, SimTactile
from squeezelab.sim.engine import SimEngine
from squeezelab.sim.render import Snapshot, WristCameraRenderer


def snap(**kw) -> Snapshot:
    base = dict(t=1.0, width_mm=55.0, squeeze_mm=9.0, orient=1.0, fill=0.6, flow_g_s=1.2, jet_speed=1.5,
                pan_g=5.0, held=True, bubble=False)
    base.update(kw)
    return Snapshot(**base)


def stream_amount(img: np.ndarray, r: WristCameraRenderer, base: np.ndarray) -> float:
    """How much stream the image shows: the red-minus-blue excess over the same scene
    without flow, in the band below the opening (anti-aliased: sub-pixel jets count too)."""
    t0, t1 = r._stream_rows
    def rb(x):
        x = x[t0:t1].astype(float)
        return x[..., 0] - x[..., 2]
    return float(np.clip(rb(img) - rb(base), 0, None).sum())


@pytest.fixture
def renderer() -> WristCameraRenderer:
    return WristCameraRenderer(72, 96, 64.0, np.random.default_rng(0), noise=0.0, brightness_jitter=0.0)


def test_stream_is_thicker_with_more_flow_and_absent_below_yield(renderer):
    base = renderer.render(snap(flow_g_s=0.0))
    widths = [stream_amount(renderer.render(snap(flow_g_s=q)), renderer, base) for q in (0.0, 0.8, 2.0, 5.0)]
    assert widths[0] == 0
    assert 0 < widths[1] < widths[2] < widths[3]
    # Lower down the jet's width grows as sqrt(Q): 2.5x the flow, about 1.6x the ink.
    assert 1.2 < widths[2] / widths[1] < 2.2


def test_low_flow_breaks_into_drops(renderer):
    img = renderer.render(snap(flow_g_s=0.2, jet_speed=0.6))
    t0, t1 = renderer._stream_rows
    col = img[t0:t1, :, 0].max(axis=1) > 180
    assert 0 < col.sum() < len(col)          # gaps along the fall: not a continuous jet


def test_squeezing_deforms_the_bottle(renderer):
    def bottle_width_at_fingers(img):
        rows = slice(int(0.2 * 72), int(0.3 * 72))
        bright = img[rows].astype(int).sum(axis=2) > 3 * 150
        return bright.sum(axis=1).mean()

    loose = bottle_width_at_fingers(renderer.render(snap(squeeze_mm=0.0, width_mm=64.0)))
    tight = bottle_width_at_fingers(renderer.render(snap(squeeze_mm=20.0, width_mm=44.0)))
    assert tight < loose - 5


def test_image_size_is_a_config_value():
    cfg = load_config(None, sets=["rig.camera.height=340", "rig.camera.width=480"])
    r = WristCameraRenderer(cfg.rig.camera.height, cfg.rig.camera.width, 64.0, np.random.default_rng(0))
    assert r.render(snap()).shape == (340, 480, 3)


def engine_with(cfg=None):
    cfg = cfg or load_config(None)
    clock = VirtualClock()
    eng = SimEngine(cfg, clock, seed=0)
    return cfg, clock, eng


def test_fingertip_forces_carry_the_pressure_inside():
    cfg, clock, eng = engine_with()
    tac = SimTactile(cfg, clock, eng)
    w = eng.world
    w.command_gripper(0.0, 54.0, 50.0)
    eng.advance(1.0)
    w.advance_to(1.0)
    normal_low, _, cw = w.contact()
    f_low = tac._forces(1.0, normal_low, 0.0, cw)
    # Same opening, more air pressure inside (as when the nozzle is blocked by the liquid).
    w.air *= 1.02
    w._update_state(0.0)
    normal_high, _, _ = w.contact()
    f_high = tac._forces(1.0, normal_high, 0.0, cw)
    assert normal_high > normal_low
    assert f_high[:, 2].sum() < f_low[:, 2].sum() - 0.02      # more compression (negative z)
    assert f_high.shape == (4, 3) and f_high.dtype == np.float32
    assert (f_high[:, 2] <= 0).all() and (np.abs(f_high[:, :2]) <= 5).all()


def test_pressure_sensor_timing_and_resolution():
    cfg, clock, eng = engine_with()
    p = SimPressure(cfg, clock, eng)
    eng.advance(10.0)
    samples = p.pressure.drain()
    rate = (len(samples) - 1) / (samples[-1].t - samples[0].t)
    assert 45 < rate < 55                       # ~50 Hz notifications
    values = np.array([s.value for s in samples])
    assert np.allclose(values / 10.0, np.round(values / 10.0))   # 0.1 mbar steps
    assert 10 < values.std() < 40               # the MS5803's noise, not a flat line


async def test_scale_reads_at_3_to_4_hz_in_0_1_g_steps_and_tares():
    cfg, clock, eng = engine_with()
    scale = SimScale(cfg, clock, eng)
    eng.world.pan_g = 12.34
    eng.attach()

    async def run():
        await clock.sleep(5.0)
        r1 = scale.weight.drain()
        await scale.tare()
        await clock.sleep(2.0)
        return r1, scale.weight.drain()

    before, after = await clock.spawn(run())
    rate = (len(before) - 1) / (before[-1].t - before[0].t)
    assert 3.0 <= rate <= 4.0
    assert all(abs(s.value.grams * 10 - round(s.value.grams * 10)) < 1e-6 for s in before)
    assert before[-1].value.grams == pytest.approx(12.3, abs=0.15)
    assert abs(after[-1].value.grams) <= 0.1
