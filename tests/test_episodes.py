"""The episode files: round trip, the atomic rename, interrupted trials, malformed files, the manifest."""

from __future__ import annotations

import json
import threading

import h5py
import numpy as np
import pytest

from squeezelab import episodes as E
from squeezelab.episodes import EpisodeError, EpisodeWriter, StepRecord, read_episode


def rec(k: int, image: np.ndarray | None = None, t0: float = 100.0) -> StepRecord:
    return StepRecord(
        t=t0 + k / 15, phase=E.PHASE_REGULATE if k >= 3 else E.PHASE_SQUEEZE,
        qpos=np.arange(13, dtype=np.float32) + k, image=image, pressure=101_000.0 + k, ages=(0.01, 0.02, 0.03, 0.04),
        action=-0.01 * k, agent_action=-0.02 * k, command_width=60.0 - 0.01 * k, tick=k,
        scheduled=t0 + k / 15, actual=t0 + k / 15 + 1e-4, compute=1e-3,
    )


def write(path, n=40, image_shape=(8, 12), flush_every=7, **finish):
    w = EpisodeWriter(path, {"agent": "pi", "sim": True, "p_rest": 1.0, "p_init": 2.0, "setpoint": 3.0,
                             "bottle": 0, "trial": 5, "config": "{}"}, image_shape, flush_every=flush_every)
    for k in range(n):
        img = np.full(image_shape + (3,), k % 256, np.uint8) if image_shape else None
        w.append(rec(k, img))
        if k % 4 == 0:
            w.add_scale([100.0 + k / 15], [0.1 * k], [True])
        w.add_pressure([100.0 + k / 15], [101_000.0 + k])
    w.finish(finish.get("reason", "scale"), finish.get("complete", True), t_origin=100.0 + 3 / 15)
    return w.wait()


def test_round_trip_with_the_act_layout(tmp_path):
    path = write(tmp_path / E.episode_name(5))
    with h5py.File(path, "r") as f:           # plain h5py, the names the issue requires
        assert f["observations/qpos"].shape == (40, 13) and f["observations/qpos"].dtype == np.float32
        assert f["observations/images/wrist"].shape == (40, 8, 12, 3)
        assert f["observations/images/wrist"].chunks == (1, 8, 12, 3)
        assert f["action"].shape == (40, 1) and f["action"].dtype == np.float32
        assert f["observations/pressure"].dtype == np.float64
        assert f["scale/time"].shape == f["scale/weight"].shape == (10,)
        for a in E.REQUIRED_ATTRS:
            assert a in f.attrs, a
        assert bool(f.attrs["sim"]) and f.attrs["stop_reason"] == "scale" and bool(f.attrs["complete"])
    ep = read_episode(path, images=True)
    # Time counts from regulation: the first three steps (the squeeze) are negative.
    assert ep.time[:3] == pytest.approx([-3 / 15, -2 / 15, -1 / 15])
    assert ep.time[3] == pytest.approx(0.0)
    assert ep.scale_time[0] == pytest.approx(-3 / 15)
    assert (ep.phase[:3] == E.PHASE_SQUEEZE).all() and (ep.phase[3:] == E.PHASE_REGULATE).all()
    assert ep.qpos[7, 0] == 7.0 and ep.action[10, 0] == pytest.approx(-0.1)
    assert ep.images[9].max() == 9
    assert ep.pressure[-1] == 101_039.0
    assert ep.attrs["duration_s"] == pytest.approx(36 / 15)


def test_file_appears_only_when_complete(tmp_path):
    final = tmp_path / "episode_0000.hdf5"
    gate = threading.Event()
    w = EpisodeWriter(final, {"agent": "pi"}, None, flush_every=2)
    for k in range(5):
        w.append(rec(k))
    # Before finish: only the temporary name exists.
    w._q.put(("chunk", w._new_chunk()))
    for _ in range(100):
        if w.tmp.exists():
            break
        gate.wait(0.01)
    assert w.tmp.exists() and not final.exists()
    assert E.list_episodes(tmp_path) == []
    w.finish("scale", True)
    w.wait()
    assert final.exists() and not w.tmp.exists()
    assert E.list_episodes(tmp_path) == [final]
    assert E.next_episode_index(tmp_path) == 1


def test_interrupted_trial_is_kept_and_flagged(tmp_path):
    path = write(tmp_path / "episode_0001.hdf5", n=10, reason="interrupted", complete=False)
    ep = read_episode(path)
    assert not ep.complete and ep.stop_reason == "interrupted" and len(ep.time) == 10


def test_unknown_stop_reason_is_refused(tmp_path):
    w = EpisodeWriter(tmp_path / "episode_0000.hdf5", {"agent": "pi"}, None)
    with pytest.raises(ValueError):
        w.finish("because", True)
    w.finish("fault", False)
    w.wait()


@pytest.mark.parametrize("kind", ["text", "truncated", "missing", "mismatch"])
def test_malformed_files_give_a_clear_error(tmp_path, kind):
    good = write(tmp_path / "episode_0000.hdf5", image_shape=None)
    bad = tmp_path / "bad.hdf5"
    if kind == "text":
        bad.write_text("not an hdf5 file")
        msg = "not an HDF5 file|corrupt"
    elif kind == "truncated":
        bad.write_bytes(good.read_bytes()[:2000])
        msg = "truncated|corrupt|unreadable"
    elif kind == "missing":
        bad.write_bytes(good.read_bytes())
        with h5py.File(bad, "a") as f:
            del f["observations/pressure"]
        msg = "missing /observations/pressure"
    else:
        bad.write_bytes(good.read_bytes())
        with h5py.File(bad, "a") as f:
            del f["observations/pressure"]
            f["observations/pressure"] = np.zeros(3)
        msg = "do not match"
    with pytest.raises(EpisodeError, match=msg) as e:
        read_episode(bad)
    assert str(bad) in str(e.value)


def test_manifest_is_written_atomically(tmp_path):
    m = E.read_manifest(tmp_path)
    m["trials"].append({"file": "episode_0000.hdf5"})
    E.write_manifest(tmp_path, m)
    data = json.loads((tmp_path / E.MANIFEST).read_text())
    assert data["trials"][0]["file"] == "episode_0000.hdf5"
    assert not list(tmp_path.glob(".*.tmp"))
    (tmp_path / E.MANIFEST).write_text("{broken")
    with pytest.raises(EpisodeError, match="unreadable manifest"):
        E.read_manifest(tmp_path)
