"""The keyboard operator: key parsing, and one real run driven through a terminal (tmux send-keys).

The tmux tests start ``squeezelab collect --agent teleop --operator keyboard``
in a detached tmux session on a private socket, press keys into it with
``tmux send-keys`` and check the trial file it wrote and the terminal it left.
The rig is shortened through ``--set`` so that a run takes a few seconds of
wall-clock time.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import h5py
import numpy as np
import pytest

from squeezelab.config import load_config
from squeezelab.episodes import TRIGGER
from squeezelab.sim.keyboard import KeyboardOperator

SQUEEZELAB = Path(sys.executable).with_name("squeezelab")

# A quick rig: short arm moves and waits, no camera, 3 s of regulation.
QUICK = [
    "rig.camera.driver=none",
    "sim.devices.arm.grasp_s=0.2", "sim.devices.arm.lift_s=0.2", "sim.devices.arm.turn_s=0.3",
    "sim.devices.arm.place_s=0.2", "protocol.settle_s=0.3", "protocol.average_s=0.2",
    "protocol.equalise_s=0.2",
]


# ---------------------------------------------------------------------------
# Keys, without a terminal
# ---------------------------------------------------------------------------


def _operator() -> KeyboardOperator:
    cfg = load_config(None, sets=["rig.trigger.driver=keyboard", "rig.trigger.step=0.01", "rig.trigger.big_step=0.1"])
    return KeyboardOperator(cfg, step=cfg.rig.trigger.step, big_step=cfg.rig.trigger.big_step)


def test_keys_nudge_release_and_clip() -> None:
    k = _operator()
    assert k.feed(b"kk\x1b[A") == ["up", "up", "up"]
    assert k.value == pytest.approx(0.03)
    k.feed(b"j\x1bOB")                       # j and the application-mode down arrow
    assert k.value == pytest.approx(0.01)
    k.feed(b"K")
    assert k.value == pytest.approx(0.11)
    k.feed(b" ")
    assert k.value == 0.0
    k.feed(b"jJ-")                           # never below released ...
    assert k.value == 0.0
    k.feed(b"K" * 15)                        # ... nor above fully squeezed
    assert k.value == 1.0
    assert k(12.3) == 1.0                    # the trigger's source reads the value


def test_escape_sequence_split_across_reads_and_unknown_keys() -> None:
    k = _operator()
    assert k.feed(b"\x1b[") == []            # half an arrow: wait for the rest
    assert k.feed(b"A") == ["up"]
    assert k.feed(b"x\x1b[5~z") == ["big up"]   # unknown keys are ignored
    assert k.value == pytest.approx(0.11)


def test_target_width_is_the_teleop_mapping() -> None:
    k = _operator()
    assert k.target_width() == pytest.approx(64.5)
    k.value = 1.0
    assert k.target_width() == pytest.approx(20.0)


# ---------------------------------------------------------------------------
# Through a real terminal
# ---------------------------------------------------------------------------

needs_tmux = pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")


class Tmux:
    """One detached tmux session on a private socket (never the user's own server)."""

    def __init__(self, command: str) -> None:
        self.socket = f"squeezelab-test-{uuid.uuid4().hex[:10]}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("TMUX")}
        self._run("new-session", "-d", "-s", "kb", "-x", "120", "-y", "40", command, env=env)

    def _run(self, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
        return subprocess.run(["tmux", "-L", self.socket, *args], check=False, capture_output=True,
                              text=True, env=env, timeout=10)

    def keys(self, *keys: str) -> None:
        self._run("send-keys", "-t", "kb", *keys)

    def screen(self) -> str:
        return self._run("capture-pane", "-p", "-t", "kb").stdout

    def kill(self) -> None:
        self._run("kill-server")


def _start(tmp_path: Path, out: Path, extra: list[str]) -> tuple[Tmux, Path, Path]:
    rc_file, stty_file = tmp_path / "rc", tmp_path / "stty"
    sets = " ".join(f"--set {shlex.quote(s)}" for s in QUICK + extra)
    cmd = (f"cd {shlex.quote(str(tmp_path))} && {shlex.quote(str(SQUEEZELAB))} collect --agent teleop "
           f"--operator keyboard --trials 1 --out {shlex.quote(str(out))} {sets}; "
           f"echo $? > {rc_file}; stty -a > {stty_file}; sleep 30")
    return Tmux(cmd), rc_file, stty_file


def _wait(cond, timeout: float, tick: float = 0.1, each=None) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        if each is not None:
            each()
        time.sleep(tick)
    return cond()


def _terminal_restored(stty_file: Path) -> None:
    words = stty_file.read_text().split()
    assert "icanon" in words and "echo" in words, "the terminal was left in cbreak mode"


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(90)          # 10 s
@needs_tmux
def test_keyboard_operator_squeezes_through_tmux(tmp_path: Path) -> None:
    out = tmp_path / "teleop"
    tmux, rc_file, stty_file = _start(tmp_path, out, ["protocol.max_duration_s=3"])
    try:
        presses = iter(range(10_000))

        def press() -> None:
            # Squeeze steadily: k and the up arrow in turn (about 0.033 of the trigger per second).
            tmux.keys("k" if next(presses) % 2 else "Up")

        finished = _wait(rc_file.exists, timeout=60.0, tick=0.15, each=press)
        screen = tmux.screen()
        assert finished, f"the run did not end; the terminal shows:\n{screen}"
        assert rc_file.read_text().strip() == "0", screen
        files = sorted(out.glob("episode_*.hdf5"))
        assert len(files) == 1, screen
        with h5py.File(files[0], "r") as f:
            assert f.attrs["agent"] == "teleop" and f.attrs["operator"] == "keyboard"
            assert bool(f.attrs["complete"]) and f.attrs["stop_reason"] == "timeout"
            trig = f[TRIGGER][...]
            assert len(trig) > 20
            assert np.all((trig >= 0) & (trig <= 1))
            assert trig.max() > 0.02 and np.ptp(trig) > 0.005, "the recorded trigger did not move"
            # The trigger drove the gripper: the commanded opening closed from the loose grasp.
            assert f["command/width"][-1] < 64.5 - 0.5
        _terminal_restored(stty_file)
    finally:
        tmux.kill()


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 7 s
@needs_tmux
def test_q_ends_the_run_like_ctrl_c(tmp_path: Path) -> None:
    out = tmp_path / "teleop"
    tmux, rc_file, stty_file = _start(tmp_path, out, ["protocol.max_duration_s=60"])
    try:
        # Wait until the trial's file is open (regulation is about to start), squeeze a bit, then quit.
        opened = _wait(lambda: any(out.glob(".episode_*.partial")), timeout=30.0)
        assert opened, tmux.screen()
        for _ in range(5):
            tmux.keys("k")
            time.sleep(0.2)
        tmux.keys("q")
        assert _wait(rc_file.exists, timeout=20.0), tmux.screen()
        assert rc_file.read_text().strip() == "0"
        files = sorted(out.glob("episode_*.hdf5"))
        assert len(files) == 1
        with h5py.File(files[0], "r") as f:
            assert not bool(f.attrs["complete"]) and f.attrs["stop_reason"] == "interrupted"
            assert float(f.attrs["duration_s"]) < 30.0
        _terminal_restored(stty_file)
    finally:
        tmux.kill()


def test_keyboard_needs_a_terminal(tmp_path: Path) -> None:
    r = subprocess.run([str(SQUEEZELAB), "collect", "--agent", "teleop", "--operator", "keyboard", "--trials", "1",
                        "--out", str(tmp_path / "x")], stdin=subprocess.DEVNULL, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert "needs a terminal" in r.stderr
    assert not (tmp_path / "x").exists()
