"""The collection protocol's state machine, on the simulated rig: every transition and stop reason."""

from __future__ import annotations

import asyncio
import math

import h5py
import pytest

from squeezelab.agents.registry import make_agent
from squeezelab.config import load_config
from squeezelab.episodes import list_episodes, read_episode, read_manifest
from squeezelab.protocols.collect import State
from squeezelab.session import run_collection

S = State


def fast_cfg(**sets):
    """The simulated rig without a camera, with short waits, so a trial takes milliseconds."""
    over = {"rig.camera": {"driver": "none"}}
    over.update(sets)
    return load_config(None, overrides=over)


def collect(cfg, agent="pi", out=None, trials=None, bottles=None, setup=None, **kw):
    a = make_agent(agent, cfg, **kw)
    return asyncio.run(run_collection(cfg, a, out, trials=trials, bottles=bottles, live=False, setup=setup))


def test_one_trial_walks_the_states_in_order(tmp_path):
    res = collect(fast_cfg(), trials=1, out=tmp_path)
    h = res.status.history
    assert h[:6] == [S.GRASP, S.LIFT, S.READ_UPRIGHT, S.INVERT, S.SETTLE, S.REFILL_CHECK]
    assert h[6:8] == [S.PREPARE, S.SQUEEZE]
    assert h[8:] == [S.REGULATE, S.FINISH_TRIAL, S.UPRIGHT, S.EQUALISE, S.RELEASE, S.PLACE, S.DONE]
    r = res.status.results[0]
    assert r.stop_reason == "scale" and r.complete
    ep = read_episode(tmp_path / "episode_0000.hdf5")
    assert ep.scale_weight[-1] >= 25.0 - 0.5
    assert ep.attrs["setpoint"] == pytest.approx(ep.attrs["p_rest"] + 1200.0)
    lo, hi = -2500, 2500
    assert lo <= ep.attrs["p_init"] - ep.attrs["p_rest"] <= hi


def test_next_trial_reuses_the_bottle_after_upright_release_invert(tmp_path):
    res = collect(fast_cfg(), trials=2, out=tmp_path)
    h = res.status.history
    i = h.index(S.RELEASE)
    assert h[i + 1:i + 5] == [S.INVERT, S.SETTLE, S.REFILL_CHECK, S.PREPARE]
    eps = [read_episode(p) for p in list_episodes(tmp_path)]
    assert [e.attrs["bottle"] for e in eps] == [0, 0]
    assert [e.attrs["trial_in_bottle"] for e in eps] == [1, 2]
    # The second trial's P_rest is lower: less liquid, less hydrostatic head.
    assert eps[1].attrs["p_rest"] < eps[0].attrs["p_rest"]


def test_empty_bottle_is_detected_placed_and_refilled(tmp_path):
    # A small filling: one trial empties it.
    cfg = fast_cfg(**{"sim.bottle.fill_g": 45.0, "sim.bottle.fill_jitter_g": 0.0})
    res = collect(cfg, bottles=2, out=tmp_path)
    h = res.status.history
    i = h.index(S.EMPTY)
    assert h[i:i + 4] == [S.EMPTY, S.PLACE, S.REFILL, S.GRASP]
    assert res.status.bottles_done == 2
    assert h[-2:] == [S.PLACE, S.DONE]
    bottles = {read_episode(p).attrs["bottle"] for p in list_episodes(tmp_path)}
    assert bottles == {0, 1}


def test_squeeze_to_p_init_is_recorded_with_negative_time(tmp_path):
    # Force P_init above the rest pressure: the protocol must squeeze at 5 mm/s first.
    cfg = fast_cfg(**{"protocol.p_init_window_pa": [1500.0, 1500.0]})
    collect(cfg, trials=1, out=tmp_path)
    ep = read_episode(tmp_path / "episode_0000.hdf5")
    squeeze = ep.time < 0
    assert squeeze.sum() > 3
    assert (ep.phase[squeeze] == 0).all() and (ep.phase[~squeeze] == 1).all()
    # 5 mm/s at 15 Hz: one third of a millimetre per step.
    assert ep.action[squeeze][:, 0] == pytest.approx(-5.0 / 15, abs=1e-5)
    # It stopped once the pressure reached P_init (within the sensor's latency).
    assert ep.pressure[~squeeze][0] >= ep.attrs["p_init"] - 60


def test_p_init_below_rest_starts_regulation_at_once(tmp_path):
    cfg = fast_cfg(**{"protocol.p_init_window_pa": [-2000.0, -1000.0]})
    res = collect(cfg, trials=1, out=tmp_path)
    assert S.SQUEEZE in res.status.history
    ep = read_episode(tmp_path / "episode_0000.hdf5")
    assert (ep.time >= 0).all()


def test_w_min_stops_the_trial(tmp_path):
    # A W_min just below the grasp: the PI reaches it at once.
    cfg = fast_cfg(**{"safety.w_min_mm": 60.0})
    res = collect(cfg, trials=1, out=tmp_path)
    r = res.status.results[0]
    assert r.stop_reason == "w_min" and r.complete
    ep = read_episode(tmp_path / "episode_0000.hdf5")
    assert ep.qpos[:, 0].min() >= 60.0 - 0.1


def test_timeout_stops_the_trial(tmp_path):
    cfg = fast_cfg(**{"protocol.max_duration_s": 3.0})
    res = collect(cfg, "constant", trials=1, out=tmp_path, speed=0.0)
    assert res.status.results[0].stop_reason == "timeout"
    ep = read_episode(tmp_path / "episode_0000.hdf5")
    assert 2.9 <= ep.time[-1] <= 3.0


class NaNAgent:
    name = "nan"
    privileged = False
    needs = ("gripper",)
    p_init = "rest"
    setpoint_offset = math.nan

    def reset(self, context):
        self.k = 0

    def act(self, obs):
        self.k += 1
        return math.nan if self.k > 5 else -0.01


def test_non_finite_action_ends_the_trial_as_fault_and_the_run_goes_on(tmp_path):
    cfg = fast_cfg()
    res = asyncio.run(run_collection(cfg, NaNAgent(), tmp_path, trials=2, bottles=None, live=False))
    reasons = [r.stop_reason for r in res.status.results]
    assert reasons == ["fault", "fault"]
    assert "non-finite" in res.status.results[0].detail
    ep = read_episode(tmp_path / "episode_0000.hdf5")
    assert not ep.complete and len(ep.time) == 5


def test_stale_sensor_ends_the_trial_as_fault_and_the_run_waits_for_it(tmp_path):
    cfg = fast_cfg()

    def silence_tactile(rig):
        src = rig.tactile
        original = src.on_event

        def on_event(t):
            if 12.0 < t < 40.0:     # the fingertip goes quiet during the first regulation
                return 40.0
            return original(t)

        src.on_event = on_event

    res = collect(cfg, trials=2, out=tmp_path, setup=silence_tactile)
    first, second = res.status.results
    assert first.stop_reason == "fault" and "tactile" in first.detail
    assert second.stop_reason == "scale" and second.complete


def test_a_sensor_that_never_comes_back_ends_the_run(tmp_path):
    cfg = fast_cfg(**{"protocol.fault_wait_s": 30.0})

    def kill_tactile(rig):
        src = rig.tactile
        original = src.on_event
        src.on_event = lambda t: original(t) if t < 12.0 else t + 1.0e6

    res = collect(cfg, trials=3, out=tmp_path, setup=kill_tactile)
    assert [r.stop_reason for r in res.status.results] == ["fault"]
    assert "tactile" in res.status.message and res.status.history[-1] == S.DONE


def test_ctrl_c_keeps_the_trial_as_interrupted_and_releases_the_squeeze(tmp_path):
    cfg = fast_cfg()
    holder = {}

    def arm_interrupt(rig):
        holder["rig"] = rig
        world = rig.engine.world

        def hook(t):
            # Press Ctrl-C five seconds into the first regulation.
            if world.dispensed_g > 5.0 and not holder.get("pressed"):
                holder["pressed"] = True
                holder["press"]()

        rig.clock.add_advance_hook(hook)

    from squeezelab import session

    orig = session.RunControl

    class Control(orig):
        def __init__(self):
            super().__init__()
            holder["press"] = lambda: self.request_stop("interrupted")

    session.RunControl = Control
    try:
        res = collect(cfg, trials=3, out=tmp_path, setup=arm_interrupt)
    finally:
        session.RunControl = orig
    assert res.interrupted
    assert [r.stop_reason for r in res.status.results] == ["interrupted"]
    with h5py.File(tmp_path / "episode_0000.hdf5", "r") as f:
        assert not bool(f.attrs["complete"]) and f.attrs["stop_reason"] == "interrupted"
        assert f["observations/pressure"].shape[0] > 10
    # The safe state: the squeeze released, the bottle turned upright and placed, the fingers open.
    rig = holder["rig"]
    world = rig.engine.world
    assert world.orient == 0.0 and rig.arm.pose == "holder"
    assert world.gripper.target == pytest.approx(cfg.protocol.open_width_mm)
    assert res.status.history[-1] == S.DONE


def test_runs_are_deterministic_under_the_seed(tmp_path):
    a = collect(fast_cfg(), trials=2, out=tmp_path / "a")
    b = collect(fast_cfg(), trials=2, out=tmp_path / "b")
    c = collect(load_config(None, overrides={"rig.camera": {"driver": "none"}, "seed": 5}), trials=2,
                out=tmp_path / "c")
    sa = [r.sigma_pa for r in a.status.results]
    assert sa == [r.sigma_pa for r in b.status.results]
    assert sa != [r.sigma_pa for r in c.status.results]


def test_appending_to_a_dataset_continues_the_numbering(tmp_path):
    collect(fast_cfg(), trials=1, out=tmp_path)
    collect(fast_cfg(), trials=1, out=tmp_path)
    names = [p.name for p in list_episodes(tmp_path)]
    assert names == ["episode_0000.hdf5", "episode_0001.hdf5"]
    m = read_manifest(tmp_path)
    assert len(m["runs"]) == 2 and [t["file"] for t in m["trials"]] == names
    # A new run starts a new bottle.
    assert [read_episode(tmp_path / n).attrs["bottle"] for n in names] == [0, 1]
