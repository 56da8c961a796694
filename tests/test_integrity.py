"""Nothing lost, nothing duplicated: one writer per dataset, write failures, signals, crash recovery.

What runs: the real collection path (``run_collection`` or the CLI in a
subprocess) on the simulated rig.  Write failures are injected where the disk
would raise them (the writer thread's HDF5 writes, the manifest's write), as
the OSError a full disk gives.
"""

from __future__ import annotations

import asyncio
import errno
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from squeezelab.config import load_config
from squeezelab.dataset import Dataset, DatasetBusy, run_seed
from squeezelab.episodes import EpisodeWriter, EpisodeWriteError, StepRecord, list_episodes, read_episode, read_manifest
from squeezelab.session import run_collection

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "squeezelab"]


def fast_cfg(**sets):
    over = {"rig.camera": {"driver": "none"}}
    over.update(sets)
    return load_config(None, overrides=over)


def collect(cfg, out, trials=2, setup=None, agent="pi"):
    from squeezelab.agents.registry import make_agent

    return asyncio.run(run_collection(cfg, make_agent(agent, cfg), out, trials=trials, bottles=None, live=False,
                                      setup=setup))


def files_intact(folder: Path) -> list[str]:
    """Every trial file reads, the manifest lists exactly them, and nothing temporary is left."""
    names = [p.name for p in list_episodes(folder)]
    for n in names:
        read_episode(folder / n)
    assert not list(folder.glob(".*.partial")) and not list(folder.glob(".*.tmp"))
    listed = [t["file"] for t in read_manifest(folder)["trials"]]
    assert sorted(listed) == sorted(names)
    return names


# ---------------------------------------------------------------------------
# One writer per dataset folder
# ---------------------------------------------------------------------------


def test_a_second_writer_is_refused_naming_the_holder(tmp_path: Path) -> None:
    holder = subprocess.Popen([sys.executable, "-c",
                               "import sys, time; from squeezelab.dataset import Dataset; "
                               f"d = Dataset.open({str(tmp_path)!r}, 'holder'); print('locked', flush=True); "
                               "sys.stdin.read()"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(DatasetBusy, match=f"pid {holder.pid}"):
            Dataset.open(tmp_path)
        r = subprocess.run([*CLI, "collect", "--trials", "1", "--out", str(tmp_path), "--quiet",
                            "--set", "rig.camera.driver=none"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2
        assert f"pid {holder.pid}" in r.stderr and str(tmp_path) in r.stderr and "Traceback" not in r.stderr
        assert not list_episodes(tmp_path)
    finally:
        holder.stdin.close()
        holder.wait(10)
    # The holder is gone: the lock went with it.
    Dataset.open(tmp_path).close()


def test_a_finished_file_never_replaces_an_existing_one(tmp_path: Path) -> None:
    target = tmp_path / "episode_0000.hdf5"
    target.write_bytes(b"somebody else's trial")
    w = EpisodeWriter(target, {"agent": "pi"}, image_shape=None)
    w.append(StepRecord(t=0.0, phase=1, qpos=np.zeros(13, np.float32), image=None, pressure=1e5,
                        ages=(0, 0, 0, 0), action=0.0, agent_action=0.0, command_width=60.0, tick=0, scheduled=0.0,
                        actual=0.0, compute=0.0))
    w.finish("scale", True)
    with pytest.raises(EpisodeWriteError, match="already exists"):
        w.wait()
    assert target.read_bytes() == b"somebody else's trial"


# ---------------------------------------------------------------------------
# A trial that could not be written is never reported complete
# ---------------------------------------------------------------------------


def test_disk_full_mid_trial_loses_that_trial_only_and_stops_safely(tmp_path: Path, monkeypatch) -> None:
    cfg = fast_cfg(**{"episodes.flush_every": 20})
    real = EpisodeWriter._write_chunk
    calls = {"n": 0}

    def write_chunk(self, c):
        if self.path.name == "episode_0001.hdf5":
            calls["n"] += 1
            if calls["n"] == 3:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, c)

    monkeypatch.setattr(EpisodeWriter, "_write_chunk", write_chunk)
    holder = {}
    res = collect(cfg, tmp_path, trials=4, setup=lambda rig: holder.setdefault("rig", rig))
    results = res.status.results
    assert [r.complete for r in results] == [True, False]
    assert results[1].lost and results[1].file is None
    assert not res.ok and res.stop_reason == "write error"
    assert len(res.lost) == 1 and "trial 1 lost" in res.lost[0] and "no space left on device" in res.lost[0]
    assert files_intact(tmp_path) == ["episode_0000.hdf5"]
    # The rig ended safe: released, upright, placed, fingers open.
    rig = holder["rig"]
    assert rig.arm.pose == "holder" and rig.engine.world.orient == 0.0
    assert rig.engine.world.gripper.target == pytest.approx(cfg.protocol.open_width_mm)


def test_no_room_for_the_manifest_keeps_the_trial_file_and_says_so(tmp_path: Path, monkeypatch) -> None:
    import squeezelab.dataset as dataset_module

    real = dataset_module.write_manifest
    calls = {"n": 0}

    def write_manifest(folder, data):
        calls["n"] += 1
        if calls["n"] == 2:                      # the run's entry passes; the first trial's does not
            (Path(folder) / ".manifest.json.tmp").write_text("{")
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(folder, data)

    monkeypatch.setattr(dataset_module, "write_manifest", write_manifest)
    res = collect(fast_cfg(), tmp_path, trials=3)
    assert not res.ok and len(res.status.results) == 1
    assert "manifest.json could not be updated (no space left on device)" in res.lost[0].lower()
    assert "episode_0000.hdf5 itself is kept" in res.lost[0]
    assert read_episode(tmp_path / "episode_0000.hdf5").complete
    assert not (tmp_path / ".manifest.json.tmp").exists()
    # The files are the truth: the next run numbers after the file on disk.
    with Dataset.open(tmp_path) as d:
        assert d.next_index == 1


# ---------------------------------------------------------------------------
# Signals and crashes, through the command line
# ---------------------------------------------------------------------------

QUICK = ["--set", "rig.camera.driver=none", "--set", "sim.devices.arm.grasp_s=0.2", "--set", "sim.devices.arm.lift_s=0.2",
         "--set", "sim.devices.arm.turn_s=0.2", "--set", "sim.devices.arm.place_s=0.2",
         "--set", "protocol.settle_s=1.5", "--set", "protocol.equalise_s=0.3", "--set", "episodes.flush_every=5"]


def _start_realtime(out: Path, trials: int = 3) -> subprocess.Popen:
    return subprocess.Popen([*CLI, "collect", "--realtime", "--quiet", "--trials", str(trials), "--out", str(out),
                             *QUICK], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_partial(out: Path, timeout: float = 60.0, min_bytes: int = 20_000) -> Path:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        for p in out.glob(".episode_*.hdf5.partial"):
            if p.stat().st_size >= min_bytes:
                return p
        time.sleep(0.05)
    raise AssertionError("the trial never started")


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 9 s
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_stop_signal_ends_the_run_as_ctrl_c_does(tmp_path: Path, sig: int) -> None:
    proc = _start_realtime(tmp_path)
    try:
        _wait_for_partial(tmp_path)
        time.sleep(0.5)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    names = files_intact(tmp_path)
    assert names == ["episode_0000.hdf5"]
    ep = read_episode(tmp_path / names[0])
    assert not ep.complete and ep.stop_reason == "interrupted"
    assert "safe state" in " ".join(out.split())


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 8 s
def test_after_sigkill_the_next_run_recovers_and_never_repeats_the_draws(tmp_path: Path) -> None:
    proc = _start_realtime(tmp_path)
    try:
        partial = _wait_for_partial(tmp_path)
        time.sleep(0.7)
        proc.kill()
        proc.wait(10)
    finally:
        proc.kill()
    assert partial.exists()
    (tmp_path / ".episode_0007.hdf5.partial").write_bytes(b"\0" * 48)      # died before its first flush
    r = subprocess.run([*CLI, "collect", "--quiet", "--trials", "2", "--out", str(tmp_path), *QUICK],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    said = " ".join(r.stdout.split())
    assert "recovered as episode_0000.hdf5" in said and "moved to lost+found" in said
    names = files_intact(tmp_path)
    assert names == ["episode_0000.hdf5", "episode_0001.hdf5", "episode_0002.hdf5"]     # no gap
    assert (tmp_path / "lost+found" / "episode_0007.hdf5.partial").exists()
    eps = [read_episode(tmp_path / n) for n in names]
    assert eps[0].attrs["recovered"] and not eps[0].complete and eps[0].stop_reason == "interrupted"
    # times count from the regulation start, as in a finished file
    reg = eps[0].phase == 1
    assert not reg.any() or abs(eps[0].time[reg][0]) < 0.02
    assert np.all(np.diff(eps[0].time) > 0) and eps[0].time[-1] < 60.0
    assert eps[1].complete and eps[2].complete
    # The same command and seed: the new trials' draws are not the killed run's.
    p_init = [e.attrs["p_init"] - e.attrs["p_rest"] for e in eps]
    assert len({round(x, 3) for x in p_init}) == 3
    m = read_manifest(tmp_path)
    assert [r_["first_trial"] for r_ in m["runs"]] == [0, 1]
    assert m["runs"][0]["seed"] != m["runs"][1]["seed"]


def test_run_seed_is_the_seed_for_a_new_dataset_and_differs_when_appending() -> None:
    assert run_seed(0, 0) == 0 and run_seed(5, 0) == 5
    seeds = {run_seed(0, i) for i in range(1, 50)}
    assert len(seeds) == 49 and 0 not in seeds
    assert run_seed(0, 7) == run_seed(0, 7) != run_seed(1, 7)


# ---------------------------------------------------------------------------
# Health: the loop checks exactly what the agent and the state need
# ---------------------------------------------------------------------------


def _silence(kind: str, after: float):
    """Make a simulated device stop publishing once simulated time passes ``after`` s."""
    def setup(rig) -> None:
        dev = rig.devices()[kind]
        original = dev.on_event
        dev.on_event = lambda t: original(t) if t < after else t + 1.0e6
    return setup


@pytest.mark.parametrize("kind", ["scale", "gripper", "pressure"])
def test_a_dead_device_ends_the_trial_as_fault_within_one_period(tmp_path: Path, kind: str) -> None:
    cfg = fast_cfg(**{"protocol.fault_wait_s": 5.0})
    res = collect(cfg, tmp_path, trials=2, setup=_silence(kind, 16.0))
    first = res.status.results[0]
    assert first.stop_reason == "fault" and first.detail.startswith(kind), first.detail
    assert not res.ok and res.stop_reason == "fault"
    ep = read_episode(tmp_path / "episode_0000.hdf5")
    assert ep.attrs["fault"].startswith(kind)
    files_intact(tmp_path)
    # Detected at the first step after the device's limit was passed: within one control period.
    dev_cfg = getattr(cfg.rig, kind)
    period = 1.0 / cfg.protocol.rate_hz
    t_dead = 16.0 - ep.attrs["t_origin"]
    assert ep.time[-1] <= t_dead + dev_cfg.stale_after_s + period + 1e-6


def test_the_trigger_is_checked_only_where_an_agent_needs_it(tmp_path: Path) -> None:
    """A dead trigger ends a teleop trial; a PI trial does not even look at it."""
    cfg = fast_cfg(**{"protocol.fault_wait_s": 5.0})
    res = collect(cfg, tmp_path / "teleop", trials=1, agent="teleop", setup=_silence("trigger", 14.0))
    assert res.status.results[0].stop_reason == "fault" and res.status.results[0].detail.startswith("trigger")
    from squeezelab.loop import needs_of
    from squeezelab.agents.registry import make_agent

    assert "trigger" in needs_of(make_agent("teleop", cfg), ("pressure",))
    assert "trigger" not in needs_of(make_agent("pi", cfg), ("pressure", "scale"))


# ---------------------------------------------------------------------------
# The policy never blocks the loop (virtual clock: the same code path, deterministic)
# ---------------------------------------------------------------------------


class ThreadAgent:
    """An agent the loop must run in its worker thread; it records the thread it ran on."""

    name = "threaded"
    privileged = False
    needs = ("gripper",)
    p_init = "rest"
    setpoint_offset = float("nan")
    runs_off_loop = True

    def __init__(self) -> None:
        self.threads: set[str] = set()

    def reset(self, context) -> None:
        pass

    def act(self, obs) -> float:
        import threading

        self.threads.add(threading.current_thread().name)
        return -0.03


def test_an_off_loop_agent_runs_in_the_worker_thread(tmp_path: Path) -> None:
    import threading

    a = ThreadAgent()
    res = asyncio.run(run_collection(fast_cfg(), a, tmp_path, trials=1, bottles=None, live=False))
    assert res.ok and res.status.results[0].complete
    assert a.threads and all(t.startswith("policy") for t in a.threads)
    assert threading.current_thread().name not in a.threads


def test_transition_tables_match_the_docstrings() -> None:
    from squeezelab.protocols.base import transition_table
    from squeezelab.protocols.collect import CollectProtocol
    from squeezelab.protocols import collect, manual
    from squeezelab.protocols.manual import ManualProtocol

    for module, proto in ((collect, CollectProtocol), (manual, ManualProtocol)):
        doc = "\n".join(line.strip() for line in module.__doc__.splitlines())
        for line in transition_table(proto).splitlines():
            assert " ".join(line.split()) in {" ".join(d.split()) for d in doc.splitlines()}, line
        # every state but DONE has a handler and an entry
        states = [s for s in proto.State if s is not proto.DONE]
        assert set(proto.TRANSITIONS) == set(states)
        assert all(callable(getattr(proto, s.name.lower(), None)) for s in states)


def test_report_outcome_exit_codes(tmp_path: Path) -> None:
    from rich.console import Console

    from squeezelab.display import report_outcome
    from squeezelab.protocols.base import RunStatus
    from squeezelab.session import RunOutcome

    con = Console(record=True, width=200)
    ok = RunOutcome(status=RunStatus(), interrupted=True, sim_seconds=1.0, overruns=0, stop_reason="terminated")
    assert report_outcome(con, ok) == 0
    lost = RunOutcome(status=RunStatus(lost=["trial 3 lost: no space"]), interrupted=False, sim_seconds=1.0,
                      overruns=0, stop_reason="write error")
    assert report_outcome(con, lost) == 1
    assert "trial 3 lost: no space" in con.export_text()
