"""`squeezelab collect` end to end on the simulated rig, as a new user runs it."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from squeezelab.cli import main
from squeezelab.episodes import list_episodes, read_manifest

REQUIRED = ["observations/qpos", "observations/images/wrist", "action", "observations/pressure", "time",
            "scale/time", "scale/weight"]


def test_collect_pi_writes_complete_trials_that_plain_h5py_reads(tmp_path, capsys):
    out = tmp_path / "pi"
    assert main(["collect", "--agent", "pi", "--trials", "2", "--out", str(out), "--quiet"]) == 0
    files = list_episodes(out)
    assert len(files) == 2
    for p in files:
        with h5py.File(p, "r") as f:
            for name in REQUIRED:
                assert name in f, name
            T = f["time"].shape[0]
            assert f["observations/qpos"].shape == (T, 13)
            assert f["observations/images/wrist"].shape == (T, 72, 96, 3)
            assert f["action"].shape == (T, 1)
            assert bool(f.attrs["complete"]) and f.attrs["agent"] == "pi" and bool(f.attrs["sim"])
            assert f.attrs["stop_reason"] in ("scale", "w_min", "timeout")
            img = f["observations/images/wrist"][T // 2]
            assert img.std() > 5          # a rendered scene, not a blank frame
    assert len(read_manifest(out)["trials"]) == 2
    assert "σ over complete trials" in capsys.readouterr().out


def test_collect_constant_drifts(tmp_path):
    out = tmp_path / "c"
    assert main(["collect", "--agent", "constant", "--speed", "0.6", "--trials", "1", "--out", str(out), "-q",
                 "--set", "rig.camera.driver=none"]) == 0
    with h5py.File(list_episodes(out)[0], "r") as f:
        p = f["observations/pressure"][...] - f.attrs["p_rest"]
        t = f["time"][...]
    # Constant speed from rest: the pressure keeps climbing instead of settling.
    early = p[(t > 2) & (t < 8)].mean()
    late = p[t > t[-1] - 4].mean()
    assert late > early + 300


def test_bad_usage_is_exit_code_2(tmp_path):
    assert main(["collect", "--agent", "nope", "--out", str(tmp_path)]) == 2
    assert main(["collect", "--agent", "pi", "--speed", "1", "--out", str(tmp_path)]) == 2
    assert main(["collect", "--set", "protocol.rate_hz=abc", "--out", str(tmp_path)]) == 2


def test_python_dash_m_works():
    r = subprocess.run([sys.executable, "-m", "squeezelab", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "collect" in r.stdout


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 11 s loaded
def test_ctrl_c_in_real_time_keeps_the_trial_and_exits_0(tmp_path):
    out = tmp_path / "rt"
    fast = ["--set", "sim.devices.arm.grasp_s=0.2", "--set", "sim.devices.arm.lift_s=0.2",
            "--set", "sim.devices.arm.turn_s=0.3", "--set", "protocol.settle_s=0.3",
            "--set", "protocol.p_init_window_pa=[-2500.0, -2000.0]"]
    proc = subprocess.Popen([sys.executable, "-m", "squeezelab", "collect", "--agent", "pi", "--trials", "3",
                             "--out", str(out), "--realtime", "--quiet", *fast],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Wait until the first trial's file is being written, then press Ctrl-C.
    deadline = time.time() + 60
    while time.time() < deadline and not list(out.glob(".episode_0000.hdf5.partial")):
        time.sleep(0.1)
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    files = list_episodes(out)
    assert len(files) == 1
    with h5py.File(files[0], "r") as f:
        assert f.attrs["stop_reason"] == "interrupted" and not bool(f.attrs["complete"])
        assert f["time"].shape[0] > 5
        # Real time: the control steps are 1/15 s apart on the wall clock.
        dt = np.diff(f["timing/actual"][...])
        assert np.median(dt) == pytest.approx(1 / 15, abs=0.005)
    assert "interrupted" in stdout


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 7 s
def test_recovery_is_reported_once(tmp_path):
    """A run killed mid-trial leaves a ``.partial``; the next start recovers it and says so
    once (Dataset.open logs it at INFO only; the session prints it), not on stdout and stderr both."""
    out = tmp_path / "rec"
    fast = ["--set", "rig.camera.driver=none", "--set", "sim.devices.arm.grasp_s=0.2",
            "--set", "sim.devices.arm.lift_s=0.2", "--set", "sim.devices.arm.turn_s=0.3",
            "--set", "protocol.settle_s=0.3", "--set", "protocol.p_init_window_pa=[-2500.0, -2000.0]",
            "--set", "episodes.flush_every=5"]
    cli = [str(Path(sys.executable).with_name("squeezelab")), "collect"]
    proc = subprocess.Popen([*cli, "--trials", "3", "--out", str(out), "--realtime", "--quiet", *fast],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not any(p.stat().st_size > 20_000 for p in out.glob(".episode_*.partial")):
            time.sleep(0.05)
        time.sleep(0.5)
    finally:
        proc.kill()
        proc.wait(10)
    r = subprocess.run([*cli, "--trials", "1", "--quiet", "--out", str(out), *fast],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    both = " ".join((r.stdout + r.stderr).split())
    assert both.count("recovered as episode_0000.hdf5") == 1, both
    assert "recovered" not in r.stderr
    assert [p.name for p in list_episodes(out)] == ["episode_0000.hdf5", "episode_0001.hdf5"]
