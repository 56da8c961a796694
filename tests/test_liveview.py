"""The rerun live view: `collect --view rrd:FILE` writes an .rrd that rerun reads back,
`squeezelab view` replays a trial, and the control loop never does the logging itself."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from squeezelab.cli import main  # noqa: E402
from squeezelab.episodes import STATE_DIM, StepRecord, list_episodes, read_episode  # noqa: E402
from squeezelab.export.samples import write_trial  # noqa: E402
from squeezelab.liveview import RerunObserver, ViewError, parse_target, replay  # noqa: E402


def rows(path) -> dict[str, int]:
    """Rows per entity in an .rrd, static rows left out."""
    out: dict[str, int] = {}
    for ch in RrdReader(str(path)).stream():
        if not ch.is_static:
            out[ch.entity_path] = out.get(ch.entity_path, 0) + ch.num_rows
    return out


def scalars(path, entity) -> np.ndarray:
    vals = []
    for ch in RrdReader(str(path)).stream():
        if ch.entity_path == entity and not ch.is_static:
            rb = ch.to_record_batch()
            col = rb.column("Scalars:scalars").to_pylist()
            vals.extend(x for v in col if v is not None for x in (v if isinstance(v, list) else [v]))
    return np.array(vals, dtype=float)


def _rec(k: int, img=None, trigger=None) -> StepRecord:
    q = np.zeros(STATE_DIM, np.float32)
    q[0] = 40 - 0.1 * k
    return StepRecord(t=10 + k / 15, phase=1, qpos=q, image=img, pressure=101_000.0 + k, ages=(0, 0, 0, 0),
                      action=-0.1, agent_action=-0.1, command_width=40 - 0.1 * k, tick=k, scheduled=0.0,
                      actual=0.0, compute=0.0, trigger=trigger)


def test_targets():
    assert parse_target("rerun") == ("spawn", None)
    assert parse_target("rrd:/tmp/x.rrd") == ("rrd", "/tmp/x.rrd")
    assert parse_target("connect:rerun+http://127.0.0.1:9876/proxy")[0] == "connect"
    with pytest.raises(ViewError):
        parse_target("rrd:")
    with pytest.raises(ViewError):
        parse_target("tensorboard")


def test_observer_streams_every_signal_to_an_rrd(tmp_path):
    path = tmp_path / "live.rrd"
    obs = RerunObserver(f"rrd:{path}")
    threads = set()
    log = obs.stream.log

    def spy(*a, **k):
        threads.add(threading.current_thread().name)
        return log(*a, **k)

    obs.stream.log = spy
    obs.trial_started({"trial": 0, "agent": "teleop", "bottle": 1, "p_rest": 101_000.0, "setpoint": 102_200.0,
                       "p_init": 101_900.0})
    img = np.full((24, 32, 3), 128, np.uint8)
    for k in range(20):
        obs.step(_rec(k, img, trigger=0.3))
        if k % 5 == 0:
            obs.scale([10 + k / 15], [0.5 * k])
    obs.trial_finished({"trial": 0, "stop_reason": "scale", "complete": True, "steps": 20, "sigma_pa": 12.0})
    obs.close()
    assert threads == {"rerun-view"}                       # nothing logged on the caller's thread
    assert obs.dropped == 0 and obs.error is None
    r = rows(path)
    for entity in ("/pressure/measured", "/pressure/setpoint", "/gripper/opening_mm", "/gripper/command_mm",
                   "/gripper/move_mm", "/trigger", "/tactile/fx", "/tactile/fz", "/camera/wrist"):
        assert r[entity] == 20, (entity, r)
    assert r["/scale/weight_g"] == 4 and r["/events"] == 2
    np.testing.assert_allclose(scalars(path, "/pressure/measured"), np.arange(20.0))      # Pa above P_rest
    np.testing.assert_allclose(scalars(path, "/pressure/setpoint"), 1200.0)


def test_a_slow_view_drops_steps_instead_of_blocking(tmp_path):
    obs = RerunObserver(f"rrd:{tmp_path / 'slow.rrd'}", queue_size=4)
    gate = threading.Event()
    real = obs._log_step
    obs._log_step = lambda rec: (gate.wait(10), real(rec))
    t0 = time.perf_counter()
    for k in range(200):
        obs.step(_rec(k))
    elapsed = time.perf_counter() - t0
    gate.set()
    obs.close()
    assert elapsed < 0.5                                    # never waited for the view
    assert 190 <= obs.dropped <= 196


def test_replay_of_a_recorded_trial(tmp_path):
    trial = write_trial(tmp_path / "ds", 0, steps=30, trigger=True, agent="teleop")
    out = tmp_path / "replay.rrd"
    r = replay(trial, f"rrd:{out}")
    assert r == {"steps": 30, "frames": 30, "scale_readings": 8}
    got = rows(out)
    for entity in ("/pressure/measured", "/pressure/setpoint", "/gripper/opening_mm", "/trigger",
                   "/tactile/fy", "/camera/wrist"):
        assert got[entity] == 30, entity
    assert got["/scale/weight_g"] == 8
    ep = read_episode(trial)
    np.testing.assert_allclose(scalars(out, "/pressure/measured"), ep.pressure - ep.attrs["p_rest"])


def test_view_command_saves_an_rrd(tmp_path, capsys):
    trial = write_trial(tmp_path / "ds", 0, steps=12)
    assert main(["view", str(trial), "--save", str(tmp_path / "t.rrd")]) == 0
    assert rows(tmp_path / "t.rrd")["/camera/wrist"] == 12
    assert main(["view", str(trial), "--save", str(tmp_path / "u.rrd"), "--connect", "x"]) == 2


def test_collect_with_view_writes_an_rrd_rerun_reads(tmp_path):
    out, rrd = tmp_path / "pi", tmp_path / "live.rrd"
    assert main(["collect", "--agent", "pi", "--trials", "2", "--out", str(out), "--quiet",
                 "--view", f"rrd:{rrd}"]) == 0
    steps = sum(len(read_episode(p, gripper=False).time) for p in list_episodes(out))
    r = rows(rrd)
    assert r["/pressure/measured"] == steps and r["/camera/wrist"] == steps
    assert r["/gripper/opening_mm"] == steps and r["/tactile/fz"] == steps
    assert r["/scale/weight_g"] > 10 and r["/events"] == 4              # two trials started and finished
    assert len(RrdReader(str(rrd)).recordings()) == 1
    assert main(["collect", "--agent", "pi", "--trials", "1", "--out", str(out), "--quiet",
                 "--view", "nonsense"]) == 2


def test_the_view_does_not_change_what_is_recorded(tmp_path):
    """Same seed with and without --view: the same trial, value for value (virtual clock)."""
    a, b = tmp_path / "plain", tmp_path / "viewed"
    assert main(["collect", "--agent", "pi", "--trials", "1", "--out", str(a), "--quiet"]) == 0
    assert main(["collect", "--agent", "pi", "--trials", "1", "--out", str(b), "--quiet",
                 "--view", f"rrd:{tmp_path / 'v.rrd'}"]) == 0
    ea, eb = (read_episode(list_episodes(d)[0], images=True) for d in (a, b))
    np.testing.assert_array_equal(ea.pressure, eb.pressure)
    np.testing.assert_array_equal(ea.qpos, eb.qpos)
    np.testing.assert_array_equal(ea.images, eb.images)
