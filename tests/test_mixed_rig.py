"""The protocol runs with any mix of real and simulated devices: one driver at a time is the real
driver, talking to its wire-level fake, while the rest of the rig is simulated.

The fakes report the simulated world (the scale the pan's weight, the bottle the pressure at
its opening, the fingertip the contact force), so the trial is physically sensible; the test
then checks the trial file holds the real driver's samples -- the very values the fake sent.
The clock is real time (the config has a real driver), so the trial is made short.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from fakes.fake_ble import FakeAir, FakeBottle
from fakes.fake_kern import FakeKernScale
from fakes.fake_magtouch import LSB, FakeFingertip, counts_for_field
from squeezelab.agents.registry import make_agent
from squeezelab.config import Config, load_config
from squeezelab.drivers.ble_bottle_config import BleBottleConfig
from squeezelab.drivers.kern_scale_config import KernScaleConfig
from squeezelab.drivers.magtouch_config import MagTouchConfig
from squeezelab.drivers import ble_bottle
from squeezelab.drivers import magtouch_calibration as mc
from squeezelab.episodes import BOTTLE_PRESSURE, list_episodes, read_episode
from squeezelab.session import run_collection

pytestmark = [pytest.mark.realtime, pytest.mark.timeout(60)]    # 7 s each

SHORT = [
    "rig.camera.driver=none", "protocol.max_duration_s=1.5", "protocol.settle_s=0.5", "protocol.average_s=0.2",
    "protocol.equalise_s=0.2", "protocol.open_width_mm=70.0", "protocol.p_init=rest",
    "sim.devices.arm.grasp_s=0.2", "sim.devices.arm.lift_s=0.2", "sim.devices.arm.turn_s=0.3",
    "sim.devices.arm.place_s=0.2",
    # Generous staleness: real time on a busy test machine.
    "rig.pressure.stale_after_s=1.0", "rig.tactile.stale_after_s=1.0", "rig.gripper.stale_after_s=1.0",
]


class Late:
    """A value source for a fake, plugged into the simulated world once the rig exists."""

    def __init__(self, default: Callable[[], Any]) -> None:
        self.fn = default

    def __call__(self) -> Any:
        return self.fn()


def base_cfg() -> Config:
    return load_config(None, sets=SHORT)


async def one_trial(cfg: Config, out: Path, setup: Callable[[Any], None]):
    assert cfg.rig.realtime                      # a real driver: the clock is real time by itself
    outcome = await run_collection(cfg, make_agent("pi", cfg), out, trials=1, bottles=1, live=False, setup=setup)
    files = list_episodes(out)
    assert len(files) == 1, outcome.status.results
    result = outcome.status.results[0]
    assert result.stop_reason in ("timeout", "scale", "w_min"), result
    return read_episode(files[0], extra=[BOTTLE_PRESSURE]), result


async def test_real_kern_scale(tmp_path: Path) -> None:
    weight = Late(lambda: 0.0)
    with FakeKernScale(rate_hz=8.0, weight=weight) as fake:
        cfg = base_cfg()
        cfg.rig.scale = KernScaleConfig(port=fake.port)

        def setup(rig: Any) -> None:
            world = rig.engine.world
            weight.fn = lambda: world.pan_g + world.impact_g

        ep, result = await one_trial(cfg, tmp_path / "kern", setup)
    sent = {g for g, _ in fake.sent}
    assert fake.tares >= 1                                     # the protocol tared the real scale
    assert len(ep.scale_weight) >= 5
    assert set(np.round(ep.scale_weight, 4)) <= {round(g, 4) for g in sent}   # the fake's readings, nothing else
    assert np.all(ep.scale_weight > -1.0) and np.all(ep.scale_weight < 30.0)  # tared pan, a little liquid
    assert np.all(np.diff(ep.scale_time) > 0)
    assert ep.scale_weight.max() > ep.scale_weight.min()            # liquid landed while regulating


async def test_real_ble_bottle(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    air = FakeAir()
    pressure = Late(lambda: (1013.25, 22.0))
    bottle = air.add(FakeBottle(rate_hz=50.0, source=pressure)).start()
    client, scanner = air.backends()
    monkeypatch.setattr(ble_bottle, "DEFAULT_BACKENDS", ble_bottle.BleakBackends(client, scanner))
    try:
        cfg = base_cfg()
        cfg.rig.pressure = BleBottleConfig(address=bottle.address, stale_after_s=1.0, scan_timeout_s=2.0)

        def setup(rig: Any) -> None:
            world = rig.engine.world
            pressure.fn = lambda: (world.sensor_pa / 100.0, 22.0)

        ep, result = await one_trial(cfg, tmp_path / "ble", setup)
    finally:
        await bottle.stop()
    sent = {float(struct.unpack("<ff", p)[0]) * 100.0 for p in bottle.sent}
    notified = ep.extra[BOTTLE_PRESSURE]
    assert len(notified) >= 20
    assert set(notified) <= sent                                   # every notification is one the bottle sent
    assert set(ep.pressure) <= sent                                # and so is every step's pressure
    assert 95_000 < result.p_rest < 110_000                        # the simulated bottle, inverted
    assert result.p_init == pytest.approx(result.p_rest)


async def test_real_magtouch_fingertip(tmp_path: Path) -> None:
    gain = 0.01                                                     # N per uT, a linear calibration
    cal = str(mc.save(tmp_path / "magtouch.npz", mc.linear(gain)))
    zero = np.array([1500, -20, 60000, 300, 2, 65535, 0, 800, 40000, 12, 7000, -3], np.int64)

    def field_counts(forces_pcb: np.ndarray) -> np.ndarray:
        return zero + counts_for_field(forces_pcb.reshape(12) / gain)

    counts = Late(lambda: zero)
    with FakeFingertip(rate_hz=100.0, counts=counts, max_step=None) as fake:
        cfg = base_cfg()
        cfg.rig.tactile = MagTouchConfig(port=fake.port, calibration=cal, baseline_samples=40, stale_after_s=1.0)

        def setup(rig: Any) -> None:
            world = rig.engine.world

            def from_contact() -> np.ndarray:
                normal, shear, _ = world.contact()
                f = np.zeros((4, 3))
                f[:, 1] = shear / 4.0
                f[:, 2] = -normal / 4.0                            # compression is negative z
                return field_counts(f)

            counts.fn = from_contact

        ep, result = await one_trial(cfg, tmp_path / "magtouch", setup)
    # What the driver must have made of every frame the fingertip sent (documented math, by hand):
    expected = []
    for c in fake.sent:
        f = ((c - zero) * LSB * gain).reshape(4, 3)
        f[:, :2] = np.clip(f[:, :2], -5, 5)
        f[:, 2] = np.clip(f[:, 2], -10, 0)
        expected.append(f[[3, 2, 0, 1]].reshape(12))
    expected = np.unique(np.round(np.array(expected, np.float32), 5), axis=0)
    recorded = ep.qpos[:, 1:]                                       # qpos = [width, 4 x 3 forces]
    assert len(recorded) >= 10
    dist = np.abs(recorded[:, None, :] - expected[None, :, :]).max(axis=2).min(axis=1)
    assert dist.max() < 1e-4                                        # each step's forces came from a sent frame
    assert np.all(recorded[:, 2::3] <= 0.0)
    assert recorded[:, 2::3].min() < -0.05                          # the fingers pressed on the bottle
