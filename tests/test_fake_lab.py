"""The fake lab: whole trials through all seven real drivers at once, each talking to its
wire-level fake, the fakes fed by one simulated world (``squeezelab sim fake-lab``).

Each test starts a :class:`~squeezelab.sim.fakelab.lab.FakeLab`, loads the rig config it
wrote (real drivers only: ble, kern, magtouch, realsense, schunk, ur3, gello), runs the
collection protocol on it and then checks the trial file against what the fakes sent: the
bottle's notifications, the scale's lines, the fingertip's frames, the gripper's positions,
the camera's frames, the trigger's angles -- and what the fakes were told: the tare, the
moves of the jaws, the arm's moves.  The clock is real time; the trials are made short, and
staleness is generous (a busy shared test machine, as in tests/test_mixed_rig.py).
"""

from __future__ import annotations

import asyncio
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from squeezelab.agents.registry import make_agent
from squeezelab.config import load_config
from squeezelab.drivers.gello_trigger import counts_to_deg
from squeezelab.drivers.realsense import Resizer
from squeezelab.episodes import (
    BOTTLE_PRESSURE, COMMAND_WIDTH, TIMING_ACTUAL, TIMING_SCHEDULED, TRIGGER, list_episodes, read_episode,
)
from squeezelab.registry import spec_of
from squeezelab.session import run_collection
from squeezelab.sim import fakelab
from squeezelab.sim.fakelab import lab as lab_mod
from squeezelab.sim.fakelab.lab import FakeLab
from squeezelab.sim.fakelab.magtouch import LSB
from squeezelab.sim.fakelab.rtde import MOVEJ, MOVEL

pytestmark = [pytest.mark.realtime, pytest.mark.timeout(300)]

SHORT = [
    "protocol.settle_s=0.6", "protocol.average_s=0.3", "protocol.equalise_s=0.3", "protocol.p_init=rest",
    "protocol.s_max_g=2.0", "protocol.max_duration_s=25.0", "protocol.fault_wait_s=1.0",
    "rig.arm.speed=0.5", "rig.arm.joint_speed=3.0",
    "rig.pressure.stale_after_s=1.0", "rig.tactile.stale_after_s=1.0", "rig.gripper.stale_after_s=1.0",
    "rig.camera.stale_after_s=1.0", "rig.trigger.stale_after_s=1.0",
]
REAL = {"pressure": "ble", "scale": "kern", "tactile": "magtouch", "camera": "realsense", "gripper": "schunk",
        "arm": "ur3", "trigger": "gello"}


def lab_config(lab: FakeLab, *extra: str):
    cfg = load_config(lab.config_path, sets=SHORT + list(extra))
    for kind, driver in REAL.items():
        section = getattr(cfg.rig, kind)
        assert section.driver == driver and spec_of(section).real, kind
    assert cfg.rig.realtime
    return cfg


def arm_moves(ur: Any) -> list[tuple[str, list[float]]]:
    """(L or J, target) of every move the fake controller's script took."""
    out = []
    for cmd, regs in ur.commands:
        if cmd in (MOVEL, MOVEJ):
            out.append(("L" if cmd == MOVEL else "J", [regs[f"input_double_register_{i}"] for i in range(6)]))
    return out


def near(a: list[float], b: list[float], tol: float = 1e-6) -> bool:
    return max(abs(x - y) for x, y in zip(a, b)) <= tol


def check_common(lab: FakeLab, path: Path, cfg) -> Any:
    """What every complete trial through the lab must show; returns the episode."""
    ep = read_episode(path, images=True, extra=[BOTTLE_PRESSURE, COMMAND_WIDTH, TIMING_ACTUAL, TIMING_SCHEDULED])
    assert ep.complete and ep.stop_reason == "scale", ep.attrs.get("stop_reason")
    a = ep.attrs
    # The refill check ran: P_rest inverted against P_upright, the bottle not empty.
    assert math.isfinite(a["p_upright"]) and math.isfinite(a["p_rest"])
    assert a["p_rest"] - a["p_upright"] > cfg.protocol.empty_threshold_pa

    # Bottle (BLE): every notification and every step's pressure is a payload the fake bottle sent.
    sent_pa = {float(struct.unpack("<ff", p)[0]) * 100.0 for p in lab.fakes["pressure"].sent}
    notified = ep.extra[BOTTLE_PRESSURE]
    assert len(notified) >= 50 and set(notified) <= sent_pa
    assert set(ep.pressure) <= sent_pa

    # Scale (Kern, pty): tared by the protocol; each reading a line the fake sent; stopped on 2 g.
    kern = lab.fakes["scale"]
    assert kern.tares >= 1
    shown = {round(g, 4) for g, _ in kern.sent}
    assert set(np.round(ep.scale_weight, 4)) <= shown
    # The stream kept its 3.5 Hz (0.29 s) through the trial: about 1.4 s to 2 g here, so 4 or 5
    # readings, the count set by the phase of the scale's clock. Several readings, and no gap as long
    # as two missed ones (0.86 s; the margin is for a reading that a loaded CI machine delivers late).
    assert len(ep.scale_weight) >= 3 and np.diff(ep.scale_time).max() < 0.8, ep.scale_time
    assert ep.scale_weight.max() >= cfg.protocol.s_max_g

    # Fingertip (MagTouch, pty): each step's forces are a frame the fake sent, through the linear
    # calibration (documented math, by hand: baseline = the lab's untouched field).
    zero = lab_mod.FINGERTIP_ZERO
    expected = []
    for c in lab.fakes["tactile"].sent:
        f = ((c - zero) * LSB * lab_mod.FINGERTIP_GAIN).reshape(4, 3)
        f[:, :2] = np.clip(f[:, :2], -5, 5)
        f[:, 2] = np.clip(f[:, 2], -10, 0)
        expected.append(f[[3, 2, 0, 1]].reshape(12))
    expected = np.unique(np.round(np.array(expected, np.float32), 5), axis=0)
    forces = ep.qpos[:, 1:]
    dist = np.abs(forces[:, None, :] - expected[None, :, :]).max(axis=2).min(axis=1)
    assert dist.max() < 0.02                    # the driver's baseline is a mean of noisy frames: within noise
    assert forces[ep.time >= 0][:, 2::3].min() < -0.2          # the fingers pressed on the bottle

    # Gripper (Schunk EGK, Modbus RTU): each step's opening is a position the fake served
    # (width = max_pos - actual_pos, float32 on the wire); each move it executed one the loop commanded.
    bks = lab.fakes["gripper"]
    max_pos = float(np.float32(lab_mod.GRIPPER_MAX_POS))
    served = np.unique(np.array([max_pos - float(np.float32(p)) for p in bks.served]))
    opening = ep.qpos[:, 0].astype(np.float64)
    assert np.abs(opening[:, None] - served[None, :]).min(axis=1).max() < 1e-4
    commanded = np.concatenate([ep.extra[COMMAND_WIDTH], [cfg.protocol.open_width_mm, cfg.grasp_width_mm]])
    moved = np.array([max_pos - float(np.float32(t)) for t, _ in bks.moves])
    assert len(moved) >= 10
    assert np.abs(moved[:, None] - commanded[None, :]).min(axis=1).max() < 1e-3
    assert opening[ep.time >= 0].min() < cfg.grasp_width_mm - 1.0           # it squeezed

    # Arm (UR3 over RTDE, in the driver's child process): the protocol's moves, the turn by moveJ.
    moves = arm_moves(lab.fakes["arm"])
    poses = cfg.rig.arm.poses
    kinds = [next((n for n, p in poses.items() if k == "L" and near(t, p)), None) if k == "L" else
             ("inverted" if near(t, lab_mod.INVERTED_Q) else "upright" if near(t, lab_mod.UPRIGHT_Q) else None)
             for k, t in moves]
    assert None not in kinds, moves
    i_inv = kinds.index("inverted")
    assert kinds[:i_inv] == ["grasp", "above_scale"] and kinds[i_inv + 1] == "upright"

    # Camera (RealSense software device): every image is a frame the camera sent, as the
    # driver crops and resizes it.
    imgs = ep.images
    assert imgs is not None and len(imgs) == len(ep.time)
    resize = Resizer(lab_mod.CAMERA_MODE[1], lab_mod.CAMERA_MODE[0], cfg.rig.camera.height, cfg.rig.camera.width)
    sent = {resize(f).tobytes() for f in lab.frames_sent}
    assert all(im.tobytes() in sent for im in imgs)
    assert len({im.tobytes() for im in imgs}) > len(imgs) // 4       # live frames, not one repeated

    # Real-time pacing at 15 Hz: steps on the 15 Hz grid.
    sched = ep.extra[TIMING_SCHEDULED]
    assert np.allclose(np.diff(sched), 1.0 / 15.0, atol=1e-6)
    return ep


async def run_one(lab: FakeLab, cfg, agent: str, out: Path, **kw: Any):
    needs_trigger = agent == "teleop"
    attrs = {"operator": cfg.rig.trigger.WHO} if needs_trigger else {}
    outcome = await run_collection(cfg, make_agent(agent, cfg), out, trials=1, bottles=None, live=False,
                                   needs_trigger=needs_trigger, agent_attrs=attrs, **kw)
    return outcome, list_episodes(out)


async def test_pi_trial_through_all_seven_real_drivers(tmp_path: Path) -> None:
    with FakeLab(tmp_path / "lab", keep_frames=True) as lab:
        assert fakelab.active_lab() is lab
        cfg = lab_config(lab)
        outcome, files = await run_one(lab, cfg, "pi", tmp_path / "pi")
        assert outcome.ok and len(files) == 1, outcome.status.results
        check_common(lab, files[0], cfg)
        # The protocol ended in the safe state: upright, placed in the holder, fingers open.
        ur = lab.fakes["arm"]
        assert near(ur.q, lab_mod.UPRIGHT_Q, 0.01)
        assert near(ur.tcp, cfg.rig.arm.poses["holder"], 0.002)
        assert lab_mod.GRIPPER_MAX_POS - lab.fakes["gripper"].peek() >= cfg.protocol.open_width_mm - 0.5
    assert fakelab.active_lab() is None


async def test_teleop_trial_the_simulated_operator_moves_the_fake_trigger(tmp_path: Path) -> None:
    with FakeLab(tmp_path / "lab", keep_frames=True) as lab:
        cfg = lab_config(lab)
        outcome, files = await run_one(lab, cfg, "teleop", tmp_path / "teleop")
        assert outcome.ok and len(files) == 1, outcome.status.results
        ep = check_common(lab, files[0], cfg)
        trig = read_episode(files[0], extra=[TRIGGER]).extra[TRIGGER]
        # Each step's trigger is an angle the fake servo showed, through the config's calibration.
        t = cfg.rig.trigger
        shown = np.array([min(1.0, max(0.0, (counts_to_deg(c) - t.open_deg) / (t.closed_deg - t.open_deg)))
                          for c in lab.world.trigger_counts])
        assert np.abs(trig[:, None] - shown[None, :]).min(axis=1).max() < 1e-5
        assert trig.max() > trig[0] + 0.03                      # the operator squeezed it
        assert lab.fakes["trigger"].reads > 100
        assert ep.attrs["operator"] == "person"


async def test_a_fake_stopped_mid_trial_ends_it_as_fault_in_the_safe_state(tmp_path: Path) -> None:
    with FakeLab(tmp_path / "lab") as lab:
        cfg = lab_config(lab, "protocol.s_max_g=25.0")
        bks = lab.fakes["gripper"]

        async def unplug_scale_while_regulating() -> None:
            n0 = None
            while True:
                await asyncio.sleep(0.05)
                if lab.world.world.orient > 0.99 and n0 is None:
                    n0 = len(bks.moves)
                if n0 is not None and len(bks.moves) > n0 + 15:      # squeezing and regulating
                    lab.stop_fake("scale")
                    return

        unplug = asyncio.ensure_future(unplug_scale_while_regulating())
        try:
            outcome, files = await run_one(lab, cfg, "pi", tmp_path / "fault")
        finally:
            unplug.cancel()
        assert lab.stopped == ["scale"]
        assert not outcome.ok and outcome.stop_reason == "fault"
        assert len(files) == 1
        ep = read_episode(files[0])
        assert ep.stop_reason == "fault" and not ep.complete
        assert "scale" in str(ep.attrs.get("fault", "")), ep.attrs.get("fault")
        # The safe stop, seen by the fakes: squeeze released (jaws open), upright, placed in the holder.
        ur = lab.fakes["arm"]
        assert near(ur.q, lab_mod.UPRIGHT_Q, 0.01)
        assert near(ur.tcp, cfg.rig.arm.poses["holder"], 0.002)
        assert lab_mod.GRIPPER_MAX_POS - bks.peek() >= cfg.protocol.open_width_mm - 0.5
        assert lab.world.world.orient < 0.01


def test_the_written_config_names_only_real_drivers_and_the_command_runs_devices(tmp_path: Path) -> None:
    from squeezelab.cli import main

    code = main(["sim", "fake-lab", "--out", str(tmp_path / "lab"), "--", "devices", "--json"])
    assert code == 0
    text = (tmp_path / "lab" / "fakelab.toml").read_text()
    for driver in REAL.values():
        assert f'driver = "{driver}"' in text
    assert fakelab.active_lab() is None


def test_calibrate_trigger_measures_the_lab_triggers_angles(tmp_path: Path) -> None:
    from squeezelab.cli import main

    code = main(["sim", "fake-lab", "--out", str(tmp_path / "lab"), "--", "calibrate-trigger", "--samples", "5"])
    assert code == 0
    t = load_config(tmp_path / "lab" / "fakelab.toml").rig.trigger
    step = 360.0 / 4096                                         # one Present Position count
    assert abs(t.open_deg - lab_mod.TRIGGER_OPEN_DEG) <= step
    assert abs(t.closed_deg - lab_mod.TRIGGER_CLOSED_DEG) <= step
    # The next session of the lab keeps the trigger's calibration (the rest of the file is rewritten).
    assert main(["sim", "fake-lab", "--out", str(tmp_path / "lab"), "--", "config", "show"]) == 0
    again = load_config(tmp_path / "lab" / "fakelab.toml").rig.trigger
    assert (again.open_deg, again.closed_deg) == (t.open_deg, t.closed_deg)
