"""The edges of a ``collect`` run: a terminal that closes, a standard output that closes,
signals during the start-up, what the run says and what it exits with.

Each case runs the real command line in a subprocess (``.venv/bin/squeezelab``, or
:data:`PROBE`: the same ``squeezelab.cli.main`` with a hook that records the simulated
rig's end state, and where a case needs it, sends a signal at a chosen moment).  A
closed terminal is a pty whose master is closed (``EIO`` on every write, no SIGHUP: it
is no controlling terminal) or a tmux session that is killed (the pty goes away and
SIGHUP arrives, from tmux and the kernel); a closed stdout is a pipe whose reader is
gone (``EPIPE``).  Every such run must end as Ctrl-C does: the trial in progress kept
(``complete = False``), the rig in its safe state, exit 0, no traceback.
"""

from __future__ import annotations

import asyncio
import errno
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
from rich.console import Console

from squeezelab.display import ConsoleStream, open_console, report_outcome, stop_line
from squeezelab.episodes import list_episodes, read_episode, read_manifest
from squeezelab.protocols.base import RunStatus, TrialResult
from squeezelab.session import RunOutcome, Stops

SQUEEZELAB = str(Path(sys.executable).with_name("squeezelab"))
PY = sys.executable

# A quick rig on the real-time clock: short arm moves, no camera, a trial of a few seconds.
FAST = ["--set", "rig.camera.driver=none", "--set", "sim.devices.arm.grasp_s=0.2",
        "--set", "sim.devices.arm.lift_s=0.2", "--set", "sim.devices.arm.turn_s=0.3",
        "--set", "sim.devices.arm.place_s=0.2", "--set", "protocol.settle_s=0.3",
        "--set", "protocol.p_init_window_pa=[-2500.0, -2000.0]", "--set", "protocol.max_duration_s=6.0",
        "--set", "episodes.flush_every=5",
        # generous staleness: real time on a busy, shared machine
        "--set", "rig.pressure.stale_after_s=1.0", "--set", "rig.tactile.stale_after_s=1.0",
        "--set", "rig.gripper.stale_after_s=1.0"]

#: ``PROBE STATE HOOK ARGV...``: ``squeezelab.cli.main(ARGV)``; afterwards STATE holds its exit code
#: and the simulated rig's end state.  HOOK: ``none``; ``sigterm-recovery`` (SIGTERM while
#: ``Dataset.open`` recovers leftovers, landing in a finaliser as it does in h5py's);
#: ``sigterm-rig-start`` (SIGTERM while the rig starts).
PROBE = r'''
import asyncio, json, os, signal, sys
state_path, hook, *argv = sys.argv[1:]
from squeezelab import session
from squeezelab.dataset import Dataset
rigs = []
orig_start = session.start_rig

async def start_rig(*a, **k):
    if hook == "sigterm-rig-start":
        os.kill(os.getpid(), signal.SIGTERM)
        await asyncio.sleep(0.2)
    rig, control = await orig_start(*a, **k)
    rigs.append(rig)
    return rig, control

session.start_rig = start_rig
if hook == "sigterm-recovery":
    orig_recover = Dataset._recover_partials

    class Finaliser:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)
            n = 0
            for _ in range(100000):
                n += 1

    def recover(self):
        Finaliser()
        return orig_recover(self)

    Dataset._recover_partials = recover

from squeezelab.cli import main
rc = 1
try:
    rc = main(argv)
finally:
    st = {"rc": rc, "end": None}
    if rigs:
        rig = rigs[-1]
        world = rig.engine.world
        st["end"] = {"orient": float(world.orient), "pose": rig.arm.pose,
                     "gripper_target": float(world.gripper.target),
                     "open_width": float(rig.cfg.protocol.open_width_mm), "tasks": len(rig.tasks)}
    with open(state_path, "w") as f:
        json.dump(st, f)
sys.exit(rc)
'''


def _probe(tmp_path: Path) -> Path:
    p = tmp_path / "probe.py"
    p.write_text(PROBE)
    return p


def _wait_for_partial(out: Path, timeout: float = 60.0, min_bytes: int = 20_000) -> Path:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        for p in out.glob(".episode_*.hdf5.partial"):
            if p.stat().st_size >= min_bytes:
                return p
        time.sleep(0.05)
    raise AssertionError("the trial never started")


def _assert_safe(state: dict) -> None:
    """The simulated rig at the end: bottle upright, in its holder, fingers open, closed."""
    end = state["end"]
    assert end is not None, state
    assert end["orient"] == 0.0 and end["pose"] == "holder", end
    assert end["gripper_target"] == pytest.approx(end["open_width"]), end
    assert end["tasks"] == 0, end                  # rig.close() ran (it clears the device tasks)


def _assert_one_interrupted_trial(out: Path, detail: str) -> None:
    files = list_episodes(out)
    assert [p.name for p in files] == ["episode_0000.hdf5"]
    ep = read_episode(files[0])
    assert not ep.complete and ep.stop_reason == "interrupted"
    assert ep.attrs.get("fault") == detail
    assert len(ep.time) > 5
    assert [t["file"] for t in read_manifest(out)["trials"]] == ["episode_0000.hdf5"]
    assert not list(out.glob(".*.partial"))


def _clean(text: str) -> None:
    assert "Traceback" not in text, text
    assert "Exception ignored" not in text, text
    assert "Errno" not in text, text


# ---------------------------------------------------------------------------
# A terminal that closes
# ---------------------------------------------------------------------------


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 8 s
def test_pty_that_goes_away_ends_the_run_like_ctrl_c(tmp_path: Path) -> None:
    """The pty's master closes (no SIGHUP: it is not the controlling terminal): every write to
    the terminal is EIO.  Before: exit 1 with an OSError traceback from the live display, and
    the rig's close skipped."""
    out = tmp_path / "ds"
    state = tmp_path / "state.json"
    master, slave = os.openpty()
    proc = subprocess.Popen([PY, str(_probe(tmp_path)), str(state), "none", "collect", "--trials", "3",
                             "--out", str(out), "--realtime", *FAST],
                            stdin=slave, stdout=slave, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "TERM": "xterm-256color", "COLUMNS": "100"})
    os.close(slave)
    seen = bytearray()

    def drain() -> None:                    # a terminal reads what it is sent
        while True:
            try:
                b = os.read(master, 65536)
            except OSError:
                return
            if not b:
                return
            seen.extend(b)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        _wait_for_partial(out)
        time.sleep(1.0)
        assert b"squeezelab collect" in seen      # the live display was on the terminal
        os.close(master)                          # the terminal goes away
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    _clean(stderr)
    assert proc.returncode == 0, stderr
    st = json.loads(state.read_text())
    assert st["rc"] == 0
    _assert_safe(st)
    _assert_one_interrupted_trial(out, "stdout closed")
    # The summary went to what is still open (stderr), and says what happened.
    said = " ".join(stderr.split())
    assert "stdout closed: the trial in progress (trial 0) was kept" in said
    assert "safe state" in said


needs_tmux = pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 8 s
@needs_tmux
def test_killed_tmux_session_ends_the_run_like_ctrl_c(tmp_path: Path) -> None:
    """A terminal that really closes: the tmux session is killed, the pty goes away, SIGHUP
    arrives (from tmux and from the kernel: more than one must not abort the safe stop)."""
    out = tmp_path / "ds"
    state = tmp_path / "state.json"
    err = tmp_path / "stderr.txt"
    sock = f"squeezelab-test-{uuid.uuid4().hex[:10]}"
    cmd = " ".join(shlex.quote(a) for a in [PY, str(_probe(tmp_path)), str(state), "none", "collect",
                                            "--trials", "3", "--out", str(out), "--realtime", *FAST])
    env = {k: v for k, v in os.environ.items() if not k.startswith("TMUX")}
    subprocess.run(["tmux", "-L", sock, "new-session", "-d", "-s", "t", "-x", "100", "-y", "40",
                    f"{cmd} 2> {shlex.quote(str(err))}"], check=True, env=env, timeout=10)
    try:
        _wait_for_partial(out)
        time.sleep(1.0)
        subprocess.run(["tmux", "-L", sock, "kill-server"], check=False, timeout=10)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60 and not state.exists():
            time.sleep(0.1)
    finally:
        subprocess.run(["tmux", "-L", sock, "kill-server"], check=False, capture_output=True, timeout=10)
    assert state.exists(), "the run did not end after its terminal closed"
    text = err.read_text()
    _clean(text)
    st = json.loads(state.read_text())
    assert st["rc"] == 0, text
    _assert_safe(st)
    ep = read_episode(list_episodes(out)[0])
    assert not ep.complete and ep.stop_reason == "interrupted" and len(list_episodes(out)) == 1
    assert ep.attrs.get("fault") in ("hangup", "stdout closed")
    assert "the trial in progress (trial 0) was kept" in " ".join(text.split())


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # under 11 s loaded
def test_repeated_sighup_never_aborts_the_safe_stop(tmp_path: Path) -> None:
    """Two SIGHUPs (a closing terminal sends more than one) stop as one does: the bottle is
    turned upright and placed, not left inverted as a second Ctrl-C would."""
    out = tmp_path / "ds"
    state = tmp_path / "state.json"
    proc = subprocess.Popen([PY, str(_probe(tmp_path)), str(state), "none", "collect", "--trials", "3", "--quiet",
                             "--out", str(out), "--realtime", *FAST],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_partial(out)
        time.sleep(1.0)
        proc.send_signal(signal.SIGHUP)
        time.sleep(0.2)
        proc.send_signal(signal.SIGHUP)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    _clean(stdout + stderr)
    assert proc.returncode == 0, stderr
    _assert_safe(json.loads(state.read_text()))
    _assert_one_interrupted_trial(out, "hangup")


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 15 s loaded
def test_under_nohup_a_sighup_is_ignored(tmp_path: Path) -> None:
    """Started with SIGHUP ignored (``nohup``): the user asked the run to outlive the terminal,
    so a SIGHUP neither stops the run nor raises; the trial runs to its end."""
    out = tmp_path / "ds"
    proc = subprocess.Popen(["nohup", SQUEEZELAB, "collect", "--trials", "1", "--quiet", "--out", str(out),
                             "--realtime", *FAST], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_partial(out)
        proc.send_signal(signal.SIGHUP)
        stdout, stderr = proc.communicate(timeout=90)
    finally:
        proc.kill()
    _clean(stdout + stderr)
    assert proc.returncode == 0, stderr
    eps = [read_episode(p) for p in list_episodes(out)]
    assert len(eps) == 1 and eps[0].stop_reason != "interrupted", eps[0].stop_reason
    assert "hangup" not in stdout + stderr


# ---------------------------------------------------------------------------
# A standard output that closes
# ---------------------------------------------------------------------------


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 8 s
def test_stdout_reader_gone_mid_trial_ends_the_run_like_ctrl_c(tmp_path: Path) -> None:
    """The reader of stdout goes away while a trial runs (``| head`` that has read enough):
    the run notices without writing, stops safely, says so on stderr, exit 0.  Before: the
    run went on, and the summary's EPIPE ended it with exit 1 and no message."""
    out = tmp_path / "ds"
    state = tmp_path / "state.json"
    r, w = os.pipe()
    proc = subprocess.Popen([PY, str(_probe(tmp_path)), str(state), "none", "collect", "--trials", "3", "--quiet",
                             "--out", str(out), "--realtime", *FAST],
                            stdout=w, stderr=subprocess.PIPE, text=True)
    os.close(w)
    try:
        _wait_for_partial(out)
        time.sleep(1.0)
        os.close(r)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    _clean(stderr)
    assert proc.returncode == 0, stderr
    _assert_safe(json.loads(state.read_text()))
    _assert_one_interrupted_trial(out, "stdout closed")
    assert "stdout closed: the trial in progress (trial 0) was kept" in " ".join(stderr.split())


def test_stdout_closed_before_the_run_collects_nothing_and_says_so(tmp_path: Path) -> None:
    """A pipe with no reader from the start: every write is EPIPE.  Python's flush at exit
    must not print "Exception ignored ... BrokenPipeError"; the run stops before its first
    trial, exit 0, one line on stderr."""
    out = tmp_path / "ds"
    r, w = os.pipe()
    os.close(r)
    p = subprocess.run([SQUEEZELAB, "collect", "--trials", "2", "--out", str(out), "--set", "rig.camera.driver=none"],
                       stdout=w, stderr=subprocess.PIPE, text=True, timeout=120)
    os.close(w)
    _clean(p.stderr)
    assert p.returncode == 0, p.stderr
    assert list_episodes(out) == []
    said = " ".join(p.stderr.split())
    assert "stdout closed before the first trial: nothing was collected" in said
    assert "was kept" not in said


@pytest.mark.e2e
def test_stdout_into_head_exits_0_without_noise(tmp_path: Path) -> None:
    """``squeezelab collect ... | head -c 10`` as a user runs it: exit 0, every trial there, and
    nothing on stderr but our own line (if the pipe closed while we still wrote)."""
    out = tmp_path / "ds"
    cmd = (f"{shlex.quote(SQUEEZELAB)} collect --trials 2 --out {shlex.quote(str(out))} --set rig.camera.driver=none "
           f"| head -c 10 > /dev/null; echo rc=${{PIPESTATUS[0]}}")
    p = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=120)
    _clean(p.stderr)
    assert p.stdout.strip() == "rc=0", p.stderr
    assert len(list_episodes(out)) == 2
    for line in p.stderr.splitlines():
        assert line.startswith("stdout closed") or not line.strip(), p.stderr


def test_console_stream_closes_once_mutes_and_tells(tmp_path: Path, monkeypatch) -> None:
    r, w = os.pipe()
    f = os.fdopen(w, "w", buffering=1)
    monkeypatch.setattr(sys, "stdout", f)
    stream = ConsoleStream("stdout")
    told: list[str] = []
    stream.add_listener(told.append)
    con = Console(file=stream, width=80)
    con.print("hello")
    assert os.read(r, 100).startswith(b"hello")
    os.close(r)                                          # the reader goes away
    con.print("lost " * 100)                             # EPIPE: no exception
    con.print("and more")
    assert stream.closed and told == ["the reader of the pipe is gone"]
    # Its descriptor now points at /dev/null: what Python still holds flushes without an error.
    assert os.path.samestat(os.fstat(w), os.stat(os.devnull))
    f.write("pending")
    f.flush()
    # What is still to be said goes to stderr.
    assert open_console(con) is not con


def test_console_stream_watch_notices_without_a_write(monkeypatch) -> None:
    r, w = os.pipe()
    f = os.fdopen(w, "w")
    monkeypatch.setattr(sys, "stdout", f)
    stream = ConsoleStream("stdout")
    told = threading.Event()
    stream.add_listener(lambda why: told.set())
    stream.watch(every_s=0.05)
    try:
        assert not told.wait(0.3)
        os.close(r)
        assert told.wait(5.0)
        assert stream.closed
    finally:
        stream.unwatch()
        f.close()


def test_a_closed_stdout_asks_for_a_stop_and_is_no_press() -> None:
    """The stream's listener asks for the safe stop (from any thread) and counts as no
    press: a SIGINT after it is the first press (a safe stop), not an abort."""
    from squeezelab.loop import RunControl

    async def go() -> tuple[RunControl, list[str]]:
        control = RunControl()
        stops = Stops(control)
        stops.install()
        aborted: list[str] = []
        stops.abort = lambda: aborted.append("abort")
        try:
            t = threading.Thread(target=stops._output_closed, args=("the terminal closed",))
            t.start()
            t.join()
            await asyncio.sleep(0.05)
            assert control.stop_requested and control.reason == "stdout closed"
            stops.on_signal("interrupted")
            stops.on_signal("hangup")          # never an abort
            assert aborted == []
            stops.on_signal("terminated")      # a second SIGINT/SIGTERM: abort at once
            assert aborted == ["abort"]
        finally:
            stops.uninstall()
        return control, aborted

    control, _ = asyncio.run(go())
    assert control.reason == "interrupted"


# ---------------------------------------------------------------------------
# Signals during the start-up
# ---------------------------------------------------------------------------


def _leave_a_crashed_trial(out: Path) -> None:
    """A run killed (SIGKILL) mid-trial: a ``.partial`` for the next start to recover."""
    proc = subprocess.Popen([SQUEEZELAB, "collect", "--realtime", "--quiet", "--trials", "3", "--out", str(out), *FAST],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for_partial(out)
        time.sleep(0.7)
    finally:
        proc.kill()
        proc.wait(10)
    assert list(out.glob(".episode_0000.hdf5.partial"))


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 7 s
def test_sigterm_during_recovery_stops_the_run_and_the_recovery_completes(tmp_path: Path) -> None:
    """SIGTERM while Dataset.open recovers a crashed run's trial, landing in a finaliser (as in
    h5py's).  Before: swallowed ("Exception ignored in ... KeyboardInterrupt"), and the run
    went on to collect 2 trials, exit 0.  Now: nothing collected, exit 0, the recovery done
    (the next start finds nothing left to recover and numbers on)."""
    out = tmp_path / "ds"
    _leave_a_crashed_trial(out)
    state = tmp_path / "state.json"
    p = subprocess.run([PY, str(_probe(tmp_path)), str(state), "sigterm-recovery", "collect", "--trials", "2",
                        "--out", str(out), "--set", "rig.camera.driver=none"],
                       capture_output=True, text=True, timeout=120)
    _clean(p.stdout + p.stderr)
    assert p.returncode == 0, p.stderr
    said = " ".join((p.stdout + p.stderr).split())
    assert "terminated before the first trial: nothing was collected; the rig was not started" in said
    assert "was kept" not in said
    assert said.count("recovered as episode_0000.hdf5") == 1
    assert [f.name for f in list_episodes(out)] == ["episode_0000.hdf5"]      # the recovered one alone
    assert not list(out.glob(".*.partial"))
    assert json.loads(state.read_text())["end"] is None                       # no rig was built
    ep = read_episode(out / "episode_0000.hdf5")
    assert ep.attrs["recovered"] and not ep.complete
    # The next start: nothing more to recover, the numbering goes on.
    p2 = subprocess.run([SQUEEZELAB, "collect", "--trials", "1", "--quiet", "--out", str(out),
                         "--set", "rig.camera.driver=none"], capture_output=True, text=True, timeout=120)
    assert p2.returncode == 0, p2.stderr
    assert "recovered" not in p2.stdout + p2.stderr
    assert [f.name for f in list_episodes(out)] == ["episode_0000.hdf5", "episode_0001.hdf5"]
    assert read_episode(out / "episode_0001.hdf5").complete


@pytest.mark.realtime
def test_sigterm_while_the_rig_starts_stops_before_the_first_trial(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    state = tmp_path / "state.json"
    p = subprocess.run([PY, str(_probe(tmp_path)), str(state), "sigterm-rig-start", "collect", "--trials", "2",
                        "--out", str(out), "--set", "rig.camera.driver=none"],
                       capture_output=True, text=True, timeout=120)
    _clean(p.stdout + p.stderr)
    assert p.returncode == 0, p.stderr
    said = " ".join((p.stdout + p.stderr).split())
    assert "terminated before the first trial: nothing was collected" in said
    assert "was kept" not in said
    assert list_episodes(out) == []
    st = json.loads(state.read_text())
    if st["end"] is not None:          # the rig was built: it was closed at rest
        assert st["end"]["tasks"] == 0 and st["end"]["orient"] == 0.0 and st["end"]["pose"] == "holder"


# ---------------------------------------------------------------------------
# What a stop says, and the exit codes
# ---------------------------------------------------------------------------


def _result(trial: int, reason: str, complete: bool, lost: bool = False) -> TrialResult:
    return TrialResult(trial=trial, bottle=0, trial_in_bottle=trial + 1, file=None, stop_reason=reason,
                       complete=complete, duration_s=1.0, sigma_pa=1.0, flow_g_s=1.0, rmse_g=0.1, p_rest=0.0,
                       p_init=-2000.0, steps=10, lost=lost)


def test_a_stop_says_what_happened() -> None:
    none = RunOutcome(status=RunStatus(), interrupted=True, sim_seconds=0, overruns=0, stop_reason="terminated",
                      rig_started=False)
    assert stop_line(none) == "terminated before the first trial: nothing was collected; the rig was not started"
    started = RunOutcome(status=RunStatus(), interrupted=True, sim_seconds=0, overruns=0, stop_reason="interrupted")
    assert "before the first trial" in stop_line(started) and "safe state" in stop_line(started)
    mid = RunOutcome(status=RunStatus(results=[_result(0, "scale", True), _result(1, "interrupted", False)]),
                     interrupted=True, sim_seconds=1, overruns=0, stop_reason="hangup")
    assert stop_line(mid).startswith("hangup: the trial in progress (trial 1) was kept with complete = False")
    between = RunOutcome(status=RunStatus(results=[_result(0, "scale", True)]), interrupted=True, sim_seconds=1,
                         overruns=0, stop_reason="interrupted")
    assert "between trials: no trial was in progress; 1 trial(s) kept" in stop_line(between)
    aborted = RunOutcome(status=RunStatus(results=[_result(0, "interrupted", False)]), interrupted=True,
                         sim_seconds=1, overruns=0, stop_reason="interrupted", aborted=True)
    assert stop_line(aborted).startswith("interrupted, then aborted at once: the trial in progress (trial 0) was kept")
    assert "safe state" not in stop_line(aborted) and "only the squeeze was released" in stop_line(aborted)


def test_the_first_signal_says_what_it_will_do() -> None:
    from squeezelab.loop import RunControl

    said: list[str] = []

    class Con:
        def print(self, text: str, **kw) -> None:
            said.append(text)

    for in_trial, want in ((None, "stopping once the start-up is done (no trial has started)"),
                           (lambda: False, "stopping safely (no trial is in progress)"),
                           (lambda: True, "finishing this trial's file and stopping safely")):
        stops = Stops(RunControl(), Con())
        stops.in_trial = in_trial
        stops.on_signal("terminated")
        assert want in said[-1] and stops.control.reason == "terminated"
        assert ("again to abort" in said[-1]) == (in_trial is not None)


def test_a_run_that_lost_anything_never_exits_0_nor_calls_itself_complete() -> None:
    con = Console(record=True, width=200, file=open(os.devnull, "w"))
    # Stopped by a signal, but the trial in progress could not be written: exit 1.
    lost = RunOutcome(status=RunStatus(results=[_result(0, "interrupted", False, lost=True)],
                                       lost=["trial 0 lost: no space left on device"]),
                      interrupted=True, sim_seconds=1, overruns=0, stop_reason="interrupted")
    assert not lost.ok and report_outcome(con, lost) == 1
    text = con.export_text()
    assert "lost: trial 0 lost" in text and "the run did not complete" in text
    assert "the trial in progress (trial 0) was kept" not in text
    assert "interrupted: the trial in progress (trial 0) could not be written (see above); 0 trial(s) kept" in text
    # A closed stdout is a requested stop: 0 when nothing was lost.
    closed = RunOutcome(status=RunStatus(results=[_result(0, "interrupted", False)]), interrupted=True,
                        sim_seconds=1, overruns=0, stop_reason="stdout closed")
    assert closed.ok and report_outcome(con, closed) == 0
    # A write error that stopped the run: 1, even with no trial listed as lost.
    werr = RunOutcome(status=RunStatus(lost=["manifest.json: could not write (no space left on device)"]),
                      interrupted=False, sim_seconds=1, overruns=0, stop_reason="write error")
    assert report_outcome(con, werr) == 1


# ---------------------------------------------------------------------------
# Output errors at the start
# ---------------------------------------------------------------------------


def test_out_naming_a_regular_file_is_one_line_exit_2(tmp_path: Path) -> None:
    f = tmp_path / "afile"
    f.write_text("not a folder\n")
    p = subprocess.run([SQUEEZELAB, "collect", "--trials", "1", "--out", str(f), "--set", "rig.camera.driver=none"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    _clean(p.stdout + p.stderr)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(f) in " ".join(p.stderr.split()), p.stderr
    assert f.read_text() == "not a folder\n"


def _unshare_ok() -> bool:
    if shutil.which("unshare") is None or os.geteuid() != 0:
        return False
    return subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode == 0


needs_mounts = pytest.mark.skipif(not _unshare_ok(), reason="needs root and unshare -m (a private tmpfs)")


def _run_on_tmpfs(tmp_path: Path, prep: str, argv: list[str]) -> tuple[subprocess.CompletedProcess, dict]:
    """``PROBE`` with ``argv`` after ``prep`` (a shell line that mounts and fills ``tmp_path/mnt``),
    in a private mount namespace."""
    state = tmp_path / "state.json"
    cmd = " ".join(shlex.quote(a) for a in [PY, str(_probe(tmp_path)), str(state), "none", *argv])
    p = subprocess.run(["unshare", "-m", "sh", "-c", f"{prep} || exit 97; {cmd}"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode != 97, p.stderr
    return p, (json.loads(state.read_text()) if state.exists() else {})


@pytest.mark.e2e
@needs_mounts
@pytest.mark.parametrize("fault", ["erofs", "enospc"])
def test_output_error_at_start_is_one_line(tmp_path: Path, fault: str) -> None:
    """The dataset folder cannot be created or locked (a read-only or a full file system):
    one line naming the folder, exit 1, no traceback, no rig started."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if fault == "erofs":
        prep = f"mount -t tmpfs -o size=4m none {mnt} && mount -o remount,ro {mnt}"
    else:
        prep = f"mount -t tmpfs -o size=64k,nr_inodes=1 none {mnt}"     # not one inode left
    p, st = _run_on_tmpfs(tmp_path, prep, ["collect", "--trials", "1", "--out", str(mnt / "ds"),
                                           "--set", "rig.camera.driver=none"])
    _clean(p.stdout + p.stderr)
    assert p.returncode == 1, p.stdout + p.stderr
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1, p.stdout + p.stderr
    want = "read-only file system" if fault == "erofs" else "no space left on device"
    assert str(mnt) in lines[0] and want in lines[0].lower(), lines
    assert st["rc"] == 1 and st["end"] is None                    # no rig was started


@pytest.mark.e2e
@needs_mounts
def test_full_disk_before_the_first_trial_leaves_the_rig_safe_and_exits_1(tmp_path: Path) -> None:
    """The folder and its locks exist but the disk is full: the run's manifest entry cannot be
    written.  One ``lost:`` line, exit 1 (never 0, never "complete"), the rig closed at rest."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    ds = mnt / "ds"
    prep = (f"mount -t tmpfs -o size=256k none {mnt} && mkdir {ds} && touch {ds}/.lock {mnt}/.ds.lock && "
            f"{{ head -c 10000000 /dev/zero > {mnt}/fill 2>/dev/null; true; }}")
    p, st = _run_on_tmpfs(tmp_path, prep, ["collect", "--trials", "1", "--quiet", "--out", str(ds),
                                           "--set", "rig.camera.driver=none"])
    _clean(p.stdout + p.stderr)
    assert p.returncode == 1, p.stdout + p.stderr
    said = p.stdout + p.stderr
    assert said.lower().count("no space left on device") == 1, said          # said once, not logged again
    assert "lost: " in said and "the run did not complete" in said
    assert st["rc"] == 1
    if st["end"] is not None:
        assert st["end"]["tasks"] == 0 and st["end"]["orient"] == 0.0 and st["end"]["pose"] == "holder"


def test_main_maps_every_project_error_to_one_line(capsys) -> None:
    """The net under the commands: a project error a command let through is one line, exit 1;
    an OSError one line naming the path; a bug keeps its traceback."""
    from squeezelab import cli

    boom: dict[str, BaseException] = {}

    @cli.app.command("raise-for-test", hidden=True)
    def _raise() -> None:
        raise boom["e"]

    try:
        from squeezelab.episodes import EpisodeWriteError
        from squeezelab.outputs import OutputBusy, OutputRefused, OutputWriteError

        cases = [
            (EpisodeWriteError("/x/episode_0001.hdf5: no space left on device"), 1, "write error"),
            (OutputRefused("/x is a file, not a dataset folder"), 2, "error"),
            (OutputBusy("/x is being written by pid 1"), 2, "output busy"),
            (OutputWriteError("/x: could not write (read-only file system)"), 1, "write error"),
            (OSError(errno.ENOSPC, "No space left on device", "/x/manifest.json"), 1,
             "/x/manifest.json: no space left on device"),
        ]
        for e, code, label in cases:
            boom["e"] = e
            assert cli.main(["raise-for-test"]) == code
            err = capsys.readouterr().err
            assert label in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        boom["e"] = ZeroDivisionError("a bug")
        with pytest.raises(ZeroDivisionError):
            cli.main(["raise-for-test"])
    finally:
        cli.app.registered_commands[:] = [c for c in cli.app.registered_commands if c.name != "raise-for-test"]
