"""The fault matrix: inject each fault, watch the run end, check the dataset.

    .venv/bin/python benchmarks/faults.py [--quick] [--only NAME[,NAME...]] [--json FILE]

Each row runs one short collection with one fault injected -- on the simulated
rig (virtual clock), on a rig where one device is the real driver talking to its
wire-level fake (tests/fakes/: Kern scale on a pty, Schunk EGK on Modbus RTU over
loopback, UR3 through ur_rtde against the fake controller; real-time clock), or
as a ``squeezelab collect`` subprocess that is signalled, killed, run twice, or
run on a tiny tmpfs (``unshare -m``, needs root) -- and prints one line:

* **detected after** -- ms from the injection to the end of the trial it hit (the
  control loop returning its stop), or to the first held step (slow policy), or to
  the refusal (second writer);
* **end state** -- the trial's stop reason and whether the rig reached its safe
  state: squeeze released after the fault (gripper opening >= the grasp width),
  and at the end of the run the bottle upright, placed in its holder, fingers open;
* **files intact** -- every ``episode_*.hdf5`` reads with
  :func:`squeezelab.episodes.read_episode`, ``manifest.json`` lists exactly those
  files, no ``.partial`` / temp file is left, no two trials made the same ``P_init`` draw;
* **trials lost** -- trials started whose data is not in the folder;
* **exit code** -- the command's (in-process rows: what ``collect`` would return,
  :func:`squeezelab.display.report_outcome`).

The other writers' rows run ``squeezelab train``, ``export``, ``merge`` and ``view`` as
subprocesses: SIGKILL half-way through a save of ``last.pt`` and then ``--resume``;
SIGTERM / SIGHUP mid-training (``last.pt`` saved, exit 0); SIGKILL during an export or a
merge (nothing under the final name, the same command again succeeds); a second export or
merge -- and for merge a ``collect`` -- into the same ``--out`` while the first runs (the
first is paused with SIGSTOP while it holds its lock, so they meet it mid-run: refused,
exit 2, naming it), then one into the finished folder without ``--overwrite`` (refused);
``view --save`` on a full tmpfs (one line, exit 1, no ``.rrd`` under its name).  There
"end state" says what the command did, "files intact" what its output holds.

A row is ``PASS`` when it ends safe, intact, with nothing lost and the exit code
expected for it.  Everything talks to loopback only.  docs/reliability.md holds
the table as measured.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))          # the wire-level fakes (tests/fakes/)

PY = sys.executable


# ---------------------------------------------------------------------------
# The dataset check
# ---------------------------------------------------------------------------


def inspect_folder(folder: str | Path) -> dict[str, Any]:
    """What is in a dataset folder, and whether it is intact."""
    from squeezelab.episodes import list_episodes, read_episode

    folder = Path(folder)
    out: dict[str, Any] = {"folder": str(folder), "files": [], "problems": []}
    if not folder.exists():
        out["problems"].append("folder missing")
        out["intact"] = False
        return out
    files = list_episodes(folder)
    for p in files:
        entry: dict[str, Any] = {"file": p.name}
        try:
            ep = read_episode(p, gripper=False)
            a = ep.attrs
            entry.update(stop_reason=str(a.get("stop_reason")), complete=bool(a.get("complete")),
                         p_init=float(a.get("p_init", math.nan)), p_rest=float(a.get("p_rest", math.nan)), steps=len(ep.time),
                         recovered=bool(a.get("recovered", False)), fault=str(a.get("fault", "") or ""),
                         overruns=int(a.get("overruns", 0) or 0),
                         t_end=float(ep.time[-1]) if len(ep.time) else math.nan,
                         t_origin=float(a.get("t_origin", math.nan)))
        except Exception as e:  # noqa: BLE001 - that is what we are looking for
            entry["error"] = f"{type(e).__name__}: {e}"
            out["problems"].append(f"{p.name} does not read: {e}")
        out["files"].append(entry)
    leftovers = sorted(p.name for p in folder.iterdir()
                       if p.name.endswith(".partial") or p.name.endswith(".tmp"))
    if leftovers:
        out["problems"].append("left behind: " + ", ".join(leftovers))
    out["leftovers"] = leftovers
    lf = folder / "lost+found"
    out["lost_found"] = sorted(p.name for p in lf.iterdir()) if lf.exists() else []
    mpath = folder / "manifest.json"
    listed: list[str] = []
    if mpath.exists():
        try:
            m = json.loads(mpath.read_text())
            listed = [t.get("file") for t in m.get("trials", [])]
            out["runs"] = len(m.get("runs", []))
            for t in m.get("trials", []):
                f = next((e for e in out["files"] if e["file"] == t.get("file")), None)
                if f is not None and "complete" in f and bool(t.get("complete")) != f["complete"]:
                    out["problems"].append(f"manifest says {t.get('file')} complete={t.get('complete')}, "
                                           f"the file says {f['complete']}")
        except (OSError, ValueError) as e:
            out["problems"].append(f"manifest unreadable: {e}")
    elif files:
        out["problems"].append("no manifest")
    names = [p.name for p in files]
    if sorted(listed) != sorted(names):
        extra = sorted(set(listed) - set(names))
        missing = sorted(set(names) - set(listed))
        dup = sorted({n for n in listed if listed.count(n) > 1})
        out["problems"].append("manifest != files" + (f"; listed, no file: {extra}" if extra else "")
                               + (f"; file, not listed: {missing}" if missing else "")
                               + (f"; listed twice: {dup}" if dup else ""))
    # Duplicated draws: the same P_init - P_rest twice (trials that start from rest draw nothing)
    draws = [round(e["p_init"] - e["p_rest"], 6) for e in out["files"]
             if math.isfinite(e.get("p_init", math.nan)) and math.isfinite(e.get("p_rest", math.nan))
             and abs(e["p_init"] - e["p_rest"]) > 1e-9]
    if len(set(draws)) != len(draws):
        out["problems"].append("two trials made the same P_init draw (duplicated draws)")
    out["intact"] = not out["problems"]
    return out


# ---------------------------------------------------------------------------
# One row
# ---------------------------------------------------------------------------


@dataclass
class Row:
    name: str
    fault: str
    detected_ms: float | None = None
    end_state: str = ""
    safe: bool | None = None
    intact: bool | None = None
    files: str = ""
    lost: int | None = None
    exit_code: int | None = None
    expect_exit: tuple[int, ...] = (0,)
    expect_lost: int = 0          # a trial in progress when the disk fills cannot be kept: it is reported lost
    notes: list[str] = field(default_factory=list)
    warn: str = ""                # passed, but something the table should not hide
    wall_s: float = 0.0
    error: str = ""

    @property
    def passed(self) -> bool:
        return (not self.error and self.safe is True and self.intact is True and self.lost == self.expect_lost
                and self.exit_code in self.expect_exit)


# ---------------------------------------------------------------------------
# In-process runs: the session's own code, watched from the inside
# ---------------------------------------------------------------------------


class Watch:
    """Everything a row needs to see of an in-process run: the loop's stops (clock time),
    the injection time, the rig (kept after it is closed) and a timeline of its state."""

    def __init__(self) -> None:
        self.stops: list[tuple[float, str | None, str]] = []
        self.t_inject: float | None = None
        self.rig: Any = None
        self.timeline: list[tuple[float, float, float, str, float]] = []   # t, width, target, pose, orient
        self.steps: list[tuple[float, int, float, float]] = []             # t, phase, agent action, wake-up
        self.trials_started = 0
        self.results: list[Any] = []

    def first_stop_after(self, t: float | None) -> tuple[float, str | None, str] | None:
        if t is None:
            return None
        for s in self.stops:
            if s[0] >= t and s[1] is not None:
                return s
        return None


_WATCH: Watch | None = None


def _install_loop_probe() -> Callable[[], None]:
    """Record every return of ControlLoop.run (when, why) for the current row; returns the undo."""
    from squeezelab import loop as loop_mod

    orig = loop_mod.ControlLoop.run
    if getattr(orig, "_fault_probe", False):
        return lambda: None

    async def run(self, *a: Any, **k: Any):
        res = await orig(self, *a, **k)
        if _WATCH is not None:
            _WATCH.stops.append((self.clock.now(), res.stop, res.detail))
        return res

    run._fault_probe = True  # type: ignore[attr-defined]
    loop_mod.ControlLoop.run = run

    def undo() -> None:
        loop_mod.ControlLoop.run = orig

    return undo


class Observer:
    """A run_collection observer: counts trials, sees every step, fires the injection."""

    def __init__(self, watch: Watch, clock_of: Callable[[], Any], inject_at: Callable[[Any, int], bool] | None,
                 inject: Callable[[], None] | None) -> None:
        self.w = watch
        self.clock_of = clock_of
        self.inject_at = inject_at
        self.inject = inject
        self.trial = -1
        self.k_reg = 0

    def trial_started(self, attrs: dict) -> None:
        self.w.trials_started += 1
        self.trial += 1
        self.k_reg = 0

    def trial_finished(self, result: Any) -> None:
        self.w.results.append(result)

    def step(self, rec: Any) -> None:
        clock = self.clock_of()
        self.w.steps.append((clock.now(), int(rec.phase), float(rec.agent_action), float(rec.actual)))
        if rec.phase == 1:
            self.k_reg += 1
        if self.w.t_inject is None and self.inject_at is not None and self.inject_at(rec, self.k_reg) \
                and self.trial == 0:
            self.w.t_inject = clock.now()
            assert self.inject is not None
            self.inject()

    def close(self) -> None:
        pass


def _monitor(watch: Watch, rig: Any, every: float = 0.02):
    async def run() -> None:
        world = rig.engine.world if rig.engine is not None else None
        while True:
            g = rig.gripper.width.latest() if rig.gripper is not None else None
            target = world.gripper.target if world is not None and hasattr(world, "gripper") else math.nan
            watch.timeline.append((rig.clock.now(), g.value if g else math.nan, target,
                                   str(getattr(rig.arm, "pose", "?")),
                                   float(world.orient) if world is not None else math.nan))
            await rig.clock.sleep(every)

    return run()


def judge_safety(watch: Watch, cfg: Any, detect_t: float | None, *, world_orient: bool = True) -> tuple[bool, str]:
    """Released after the fault; upright, placed, open at the end."""
    parts: list[str] = []
    ok = True
    w_grasp = cfg.grasp_width_mm
    if detect_t is not None:
        after = [(t, w) for t, w, *_ in watch.timeline if t >= detect_t and math.isfinite(w)]
        at = next((t for t, w in after if w >= w_grasp - 0.3), None)
        if at is None:
            ok = False
            parts.append("squeeze NOT released")
        else:
            parts.append(f"released +{(at - detect_t) * 1e3:.0f} ms")
    rig = watch.rig
    if rig is not None:
        g = rig.gripper.width.latest() if rig.gripper is not None else None
        pose = getattr(rig.arm, "pose", None)
        world = rig.engine.world if rig.engine is not None else None
        upright = world is None or not world_orient or float(world.orient) == 0.0
        placed = pose in (None, "holder")
        opened = g is not None and g.value >= cfg.protocol.open_width_mm - 1.0
        if upright and placed and opened:
            parts.append("upright, placed, open")
        else:
            ok = False
            parts.append(f"end: {'upright' if upright else 'NOT upright'}, pose {pose}, "
                         f"opening {g.value if g else float('nan'):.1f} mm")
    return ok, "; ".join(parts)


def exit_code_of(outcome: Any) -> int:
    from rich.console import Console

    from squeezelab.display import report_outcome

    return report_outcome(Console(file=io.StringIO(), width=200), outcome)


async def run_inprocess(cfg: Any, agent: Any, out: Path, *, trials: int, watch: Watch,
                        inject_at: Callable[[Any, int], bool] | None = None, inject: Callable[[], None] | None = None,
                        setup: Callable[[Any], None] | None = None, needs_trigger: bool = False) -> Any:
    from squeezelab.session import run_collection

    global _WATCH
    _WATCH = watch
    undo = _install_loop_probe()

    def _setup(rig: Any) -> None:
        watch.rig = rig
        if setup is not None:
            setup(rig)
        rig.tasks.append(rig.clock.spawn(_monitor(watch, rig), name="fault-monitor"))

    obs = Observer(watch, lambda: watch.rig.clock, inject_at, inject)
    try:
        return await run_collection(cfg, agent, out, trials=trials, bottles=None, live=False, setup=_setup,
                                    observer=obs, needs_trigger=needs_trigger)
    finally:
        undo()
        _WATCH = None


def finish_row(row: Row, watch: Watch, outcome: Any, cfg: Any, out: Path, *, expect_stop: str = "fault",
               detect_t: float | None = None, world_orient: bool = True) -> None:
    stop = watch.first_stop_after(watch.t_inject)
    if detect_t is None and stop is not None:
        detect_t = stop[0]
    if watch.t_inject is None:
        row.error = "the fault was never injected (no trial reached the injection point)"
    if detect_t is not None and watch.t_inject is not None:
        row.detected_ms = (detect_t - watch.t_inject) * 1e3
    results = outcome.status.results
    first = results[0] if results else None
    stop_txt = f"{first.stop_reason}" if first else "no trial"
    if first is not None and first.detail:
        stop_txt += f" ({first.detail[:70]})"
    if first is not None and expect_stop and first.stop_reason != expect_stop:
        row.notes.append(f"first trial stopped as {first.stop_reason!r}, expected {expect_stop!r}")
    safe, how = judge_safety(watch, cfg, detect_t if expect_stop == "fault" else None, world_orient=world_orient)
    rest = [r.stop_reason for r in results[1:]]
    row.end_state = stop_txt + "; " + how + (f"; then {', '.join(rest)}" if rest else "")
    row.safe = safe and (first is not None and (not expect_stop or first.stop_reason == expect_stop))
    info = inspect_folder(out)
    row.intact = info["intact"]
    row.files = describe_files(info)
    lost = sum(1 for r in results if getattr(r, "lost", False))
    row.lost = max(lost, watch.trials_started - len(info["files"]))
    row.exit_code = exit_code_of(outcome)
    if outcome.lost:
        row.notes.extend(outcome.lost)


def describe_files(info: dict) -> str:
    n = len(info["files"])
    s = f"{'yes' if info['intact'] else 'NO'}: {n} file(s)"
    if info.get("lost_found"):
        s += f", lost+found: {len(info['lost_found'])}"
    if info["problems"]:
        s += " -- " + "; ".join(info["problems"])
    return s


# ---------------------------------------------------------------------------
# Configs
# ---------------------------------------------------------------------------

#: The simulated rig, virtual clock, with its 72x96 camera.
SIM: list[str] = []

#: A rig with one real driver runs in real time: short waits, short trials, generous staleness.
SHORT = [
    "rig.camera.driver=none", "protocol.max_duration_s=2.5", "protocol.settle_s=0.5", "protocol.average_s=0.2",
    "protocol.equalise_s=0.2", "protocol.open_width_mm=70.0", "protocol.p_init=rest",
    "sim.devices.arm.grasp_s=0.2", "sim.devices.arm.lift_s=0.2", "sim.devices.arm.turn_s=0.3",
    "sim.devices.arm.place_s=0.2", "protocol.fault_wait_s=20.0",
    "rig.pressure.stale_after_s=1.0", "rig.tactile.stale_after_s=1.0", "rig.gripper.stale_after_s=1.0",
]

#: The subprocess rows: ``collect --realtime`` with short moves (as tests/test_cli_collect.py).
FAST_CLI = ["--set", "sim.devices.arm.grasp_s=0.2", "--set", "sim.devices.arm.lift_s=0.2",
            "--set", "sim.devices.arm.turn_s=0.3", "--set", "protocol.settle_s=0.3",
            "--set", "protocol.p_init_window_pa=[-2500.0, -2000.0]", "--set", "protocol.max_duration_s=4.0",
            # generous staleness: real time on a busy, shared 2-core machine (as tests/test_mixed_rig.py)
            "--set", "rig.pressure.stale_after_s=1.0", "--set", "rig.tactile.stale_after_s=1.0",
            "--set", "rig.gripper.stale_after_s=1.0", "--set", "rig.camera.stale_after_s=1.0"]


def cfg_of(sets: list[str]) -> Any:
    from squeezelab.config import load_config

    return load_config(None, sets=list(sets))


def regulating_for(seconds: float, period: float = 1 / 15) -> Callable[[Any, int], bool]:
    n = max(1, round(seconds / period))
    return lambda rec, k: rec.phase == 1 and k >= n


# ---------------------------------------------------------------------------
# Rows: simulated rig, virtual clock
# ---------------------------------------------------------------------------


def row_ble_drop(work: Path, quick: bool) -> Row:
    from squeezelab.agents.registry import make_agent

    row = Row("ble_drop", "BLE drop: the pressure link goes down for 3 s mid-regulation")
    cfg = cfg_of(SIM)
    w = Watch()

    def inject() -> None:
        rig = w.rig
        rig.pressure.link_up = False
        t_back = rig.clock.now() + 3.0
        src = rig.pressure
        orig = src.on_event

        def on_event(t: float) -> float:           # no notifications while the link is down
            if t < t_back:
                return t_back
            src.link_up = True
            return orig(t)

        src.on_event = on_event

    outcome = asyncio.run(run_inprocess(cfg, make_agent("pi", cfg), work / "ds", trials=2, watch=w,
                                        inject_at=regulating_for(3.0), inject=inject))
    finish_row(row, w, outcome, cfg, work / "ds")
    return row


def _silence(dev: Any, seconds: float) -> None:
    """A simulated device stops publishing for ``seconds`` (its next event is pushed past that)."""
    t_back = dev.clock.now() + seconds
    orig = dev.on_event
    dev.on_event = lambda t: t_back if t < t_back else orig(t)


def row_stale_scale(work: Path, quick: bool) -> Row:
    from squeezelab.agents.registry import make_agent

    row = Row("stale_scale", "stale scale: the scale stops publishing for 4 s (stale after 1.5 s)")
    cfg = cfg_of(SIM)
    w = Watch()
    outcome = asyncio.run(run_inprocess(cfg, make_agent("pi", cfg), work / "ds", trials=2, watch=w,
                                        inject_at=regulating_for(3.0), inject=lambda: _silence(w.rig.scale, 4.0)))
    finish_row(row, w, outcome, cfg, work / "ds")
    row.notes.append(f"scale stale_after_s = {cfg.rig.scale.stale_after_s}")
    return row


def row_trigger_unplugged(work: Path, quick: bool) -> Row:
    from squeezelab.agents.registry import make_agent

    row = Row("trigger_unplugged", "trigger unplugged (teleop): the Gello trigger stops publishing for 3 s")
    cfg = cfg_of(SIM + ["rig.trigger.driver=sim-operator"])
    w = Watch()
    outcome = asyncio.run(run_inprocess(cfg, make_agent("teleop", cfg), work / "ds", trials=2, watch=w,
                                        inject_at=regulating_for(3.0), inject=lambda: _silence(w.rig.trigger, 3.0),
                                        needs_trigger=True))
    finish_row(row, w, outcome, cfg, work / "ds")
    row.notes.append(f"trigger stale_after_s = {cfg.rig.trigger.stale_after_s}")
    return row


class FailingAgent:
    """The PI teacher until its ``k``-th regulation step, then a bug: an exception or NaN."""

    privileged = False
    p_init = "random"

    def __init__(self, cfg: Any, mode: str, k: int = 45) -> None:
        from squeezelab.agents.registry import make_agent

        self.inner = make_agent("pi", cfg)
        self.name = f"pi-{mode}"
        self.needs = tuple(getattr(self.inner, "needs", ("pressure", "gripper")))
        self.setpoint_offset = self.inner.setpoint_offset
        self.mode = mode
        self.k_fail = k
        self.k = 0
        self.calls = 0

    def reset(self, context: Any) -> None:
        self.inner.reset(context)
        self.k = 0
        self.calls += 1

    def act(self, obs: Any) -> float:
        self.k += 1
        if self.calls == 1 and self.k >= self.k_fail:      # the first trial only: the run goes on
            if self.mode == "exception":
                raise RuntimeError("policy bug (injected)")
            return math.nan
        return self.inner.act(obs)


def _policy_row(name: str, mode: str, work: Path) -> Row:
    row = Row(name, f"policy {'raises an exception' if mode == 'exception' else 'returns NaN'} "
                    f"at regulation step 45")
    cfg = cfg_of(SIM)
    w = Watch()
    agent = FailingAgent(cfg, mode)
    marker = {"armed": False}

    def at(rec: Any, k: int) -> bool:     # the injection is the step before the agent fails
        return rec.phase == 1 and k >= agent.k_fail - 1

    outcome = asyncio.run(run_inprocess(cfg, agent, work / "ds", trials=2, watch=w, inject_at=at,
                                        inject=lambda: marker.update(armed=True)))
    # The fault happens at the next step's act(): measure from that step's deadline.
    if w.t_inject is not None:
        w.t_inject += 1.0 / cfg.protocol.rate_hz
    finish_row(row, w, outcome, cfg, work / "ds")
    return row


def row_policy_exception(work: Path, quick: bool) -> Row:
    return _policy_row("policy_exception", "exception", work)


def row_policy_nan(work: Path, quick: bool) -> Row:
    return _policy_row("policy_nan", "nan", work)


class SlowAgent:
    """A policy that computes for ``seconds`` of wall time per step (a forward pass), off the loop."""

    name = "slow"
    privileged = False
    p_init = "rest"
    runs_off_loop = True
    needs = ("gripper",)
    setpoint_offset = math.nan

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.calls = 0

    def reset(self, context: Any) -> None:
        pass

    def act(self, obs: Any) -> float:
        self.calls += 1
        time.sleep(self.seconds)
        return -0.01


def row_policy_slow(work: Path, quick: bool) -> Row:
    row = Row("policy_slow", "policy slower than the period: 100 ms per step at 15 Hz (real-time clock)")
    cfg = cfg_of(SHORT + ["rig.clock=realtime", "protocol.max_duration_s=2.0"])
    w = Watch()
    agent = SlowAgent(0.100)
    outcome = asyncio.run(run_inprocess(cfg, agent, work / "ds", trials=1, watch=w,
                                        inject_at=lambda rec, k: rec.phase == 1 and k >= 1, inject=lambda: None))
    # Injection: the first regulation step (the slow policy starts computing); detection: the first held step.
    held = [t for t, ph, a, _ in w.steps if ph == 1 and not math.isfinite(a)]
    reg = [t for t, ph, a, _ in w.steps if ph == 1]
    wake = [t for _, ph, _, t in w.steps if ph == 1]
    if reg:
        w.t_inject = reg[0]
    finish_row(row, w, outcome, cfg, work / "ds", expect_stop="timeout", detect_t=held[0] if held else None)
    r = outcome.status.results[0] if outcome.status.results else None
    info = inspect_folder(work / "ds")
    ov = info["files"][0].get("overruns") if info["files"] else None
    moved = sum(1 for _, ph, a, _ in w.steps if ph == 1 and math.isfinite(a))
    row.notes.append(f"{len(reg)} regulation steps, {len(held)} held (previous command), {moved} with an answer "
                     f"in time; file overruns = {ov}; agent called {agent.calls}x; outcome overruns "
                     f"{outcome.overruns}")
    if r is not None and r.complete and moved == 0:
        row.warn = "the trial is listed complete (timeout) although the policy never acted in time"

    gaps = []
    if len(wake) > 1:
        import numpy as np

        dt = np.diff(np.array(wake))
        gaps.append(f"loop wake-ups every {np.median(dt) * 1e3:.1f} ms (median), max {dt.max() * 1e3:.1f} ms: "
                    f"the loop never froze")
    row.notes.extend(gaps)
    return row


# ---------------------------------------------------------------------------
# Disk full: a subprocess on a tiny tmpfs, in its own mount namespace
# ---------------------------------------------------------------------------


def _cli_child(argv: list[str], state_path: Path) -> int:
    """``--child-cli STATE -- collect ...``: run the real CLI, and afterwards record what only the
    process knows (the simulated rig's final state, when each trial's loop stopped)."""
    from squeezelab import session

    global _WATCH
    watch = Watch()
    _WATCH = watch
    _install_loop_probe()
    orig = session.start_rig

    async def start_rig(cfg: Any, seed: int, setup: Any = None, **build: Any):
        rig, control = await orig(cfg, seed, setup, **build)
        watch.rig = rig
        rig.tasks.append(rig.clock.spawn(_monitor(watch, rig, every=0.05), name="fault-monitor"))
        return rig, control

    session.start_rig = start_rig
    from squeezelab.protocols import base

    from squeezelab import episodes

    write_errors: list[float] = []
    orig_run = episodes.EpisodeWriter._run

    def _run(self: Any) -> None:
        orig_run(self)
        if self.error is not None and watch.rig is not None:
            write_errors.append(watch.rig.clock.now())      # a float read: fine from this thread

    episodes.EpisodeWriter._run = _run
    orig_open = base.TrialProtocol.open_trial
    drawn = state_path.with_suffix(".trials.jsonl")

    def open_trial(self: Any, attrs: dict, **kw: Any) -> Any:
        w = orig_open(self, attrs, **kw)
        with open(drawn, "a") as fh:             # survives a SIGKILL (page cache)
            fh.write(json.dumps({"trial": self.trial_index, "p_init": attrs.get("p_init"),
                                 "p_rest": attrs.get("p_rest")}) + "\n")
        return w

    base.TrialProtocol.open_trial = open_trial
    from squeezelab.cli import main

    rc = 1
    try:
        rc = main(argv)
    finally:
        rig = watch.rig
        state: dict[str, Any] = {"rc": rc, "stops": [], "end": None, "write_errors": write_errors}
        if rig is not None:
            # clock -> monotonic: the real-time clock counts from its own start
            offset = time.monotonic() - rig.clock.now() if rig.clock.realtime else None
            state["stops"] = [(t + offset if offset is not None else None, s, d) for t, s, d in watch.stops]
            state["stops_clock"] = [(t, s, d) for t, s, d in watch.stops]
            world = rig.engine.world if rig.engine is not None else None
            g = rig.gripper.width.latest()
            cfg = rig.cfg
            state["end"] = {"orient": float(world.orient) if world is not None else None,
                            "pose": getattr(rig.arm, "pose", None), "opening": g.value if g else None,
                            "open_width": cfg.protocol.open_width_mm, "w_grasp": cfg.grasp_width_mm}
            if offset is not None:
                state["timeline"] = [(t + offset, wv) for t, wv, *_ in watch.timeline]
        state_path.write_text(json.dumps(state))
    return rc


def child_safety(state: dict | None, detect_mono: float | None) -> tuple[bool, str]:
    if not state or not state.get("end"):
        return False, "no state from the process"
    e = state["end"]
    parts = []
    ok = True
    if detect_mono is not None and state.get("timeline"):
        at = next((t for t, w in state["timeline"] if t >= detect_mono and w is not None and w >= e["w_grasp"] - 0.3),
                  None)
        if at is None:
            ok = False
            parts.append("squeeze NOT released")
        else:
            parts.append(f"released +{(at - detect_mono) * 1e3:.0f} ms")
    upright = e["orient"] in (None, 0.0)
    placed = e["pose"] in (None, "holder")
    opened = e["opening"] is not None and e["opening"] >= e["open_width"] - 1.0
    if upright and placed and opened:
        parts.append("upright, placed, open")
    else:
        ok = False
        parts.append(f"end: orient {e['orient']}, pose {e['pose']}, opening {e['opening']}")
    return ok, "; ".join(parts)


def _child_cmd(state: Path, args: list[str]) -> list[str]:
    return [PY, str(Path(__file__).resolve()), "--child-cli", str(state), "--", *args]


def _disk_row(name: str, fault: str, work: Path, size_k: int, trials: int, restart: bool = False) -> Row:
    """``collect`` (virtual clock, with the camera) on a ``size_k`` KiB tmpfs in its own mount namespace."""
    row = Row(name, fault, expect_exit=(1,))
    mnt = work / "mnt"
    mnt.mkdir(parents=True, exist_ok=True)
    state = work / "state.json"
    insp = work / "inspect.json"
    log = work / "log.txt"
    cli = ["collect", "--agent", "pi", "--trials", str(trials), "--quiet", "--out", str(mnt / "ds")]
    inner = (f"mount -t tmpfs -o size={size_k}k none {_q(str(mnt))} || exit 97; "
             f"{' '.join(map(_q, _child_cmd(state, cli)))} >{_q(str(log))} 2>&1; rc=$?; "
             f"{_q(PY)} {_q(str(Path(__file__).resolve()))} --inspect {_q(str(mnt / 'ds'))} >{_q(str(insp))}; ")
    insp2 = work / "inspect2.json"
    log2 = work / "log2.txt"
    if restart:      # room again, then the next start into the same folder
        cli2 = ["collect", "--agent", "pi", "--trials", "1", "--quiet", "--out", str(mnt / "ds")]
        inner += (f"mount -o remount,size=64m {_q(str(mnt))}; "
                  f"{' '.join(map(_q, _child_cmd(work / 'state2.json', cli2)))} >{_q(str(log2))} 2>&1; "
                  f"{_q(PY)} {_q(str(Path(__file__).resolve()))} --inspect {_q(str(mnt / 'ds'))} >{_q(str(insp2))}; ")
    inner += "exit $rc"
    t0 = time.monotonic()
    p = subprocess.run(["unshare", "-m", "sh", "-c", inner], check=False, capture_output=True, text=True, timeout=300)
    row.wall_s = time.monotonic() - t0
    if p.returncode == 97:
        row.error = "mount not permitted (needs root and unshare -m)"
        return row
    text = log.read_text() if log.exists() else ""
    row.exit_code = p.returncode
    if p.returncode < 0 or p.returncode > 128:
        row.notes.append(f"the process died of a signal (rc {p.returncode})")
    st = json.loads(state.read_text()) if state.exists() else None
    info = json.loads(insp.read_text()) if insp.exists() else {"files": [], "problems": ["no inspection"],
                                                               "intact": False, "lost_found": []}
    lost = [ln for ln in text.splitlines() if ln.startswith("lost:")]
    row.notes.extend(ln[:200] for ln in lost)
    if "Traceback" in text:
        row.notes.append("a traceback was printed")
        row.error = "traceback"
    stops = [s for s in (st or {}).get("stops_clock", []) if s[1] is not None]
    errs = (st or {}).get("write_errors", [])
    detect = None
    if errs:
        after = [s for s in stops if s[0] is not None and s[0] >= errs[0] - 1e-3]
        if after and after[0][1] == "fault":
            detect = after[0][0]
            row.detected_ms = (detect - errs[0]) * 1e3
        else:
            row.notes.append("the failed write was noticed when the trial closed (on the virtual clock the writer "
                             "thread can lag the trial): the trial ended on its own stop and was reported lost then")
    reasons = [f"{s[1]}" + (f" ({s[2][:50]})" if s[2] else "") for s in stops]
    safe, how = child_safety(st, None)
    row.end_state = (", ".join(reasons) or "no trial") + "; " + how
    row.safe = safe
    row.intact = info["intact"]
    row.files = describe_files(info)
    row.lost = sum(1 for ln in lost if ln.startswith("lost: trial"))
    row.notes.append(f"tmpfs {size_k} KiB; {len(stops)} trial(s) started, {len(info['files'])} file(s) on disk")
    if restart:
        info2 = json.loads(insp2.read_text()) if insp2.exists() else {"intact": False, "problems": ["no inspection"],
                                                                       "files": []}
        said = [ln for ln in (log2.read_text() if log2.exists() else "").splitlines() if "manifest" in ln]
        row.files = f"after the run: {row.files}; after the next start: {describe_files(info2)}"
        row.intact = bool(info["intact"]) or bool(info2["intact"])
        row.notes.append("next start said: " + (said[0][:160] if said else "nothing about the manifest"))
    return row


def _q(s: str) -> str:
    import shlex

    return shlex.quote(s)


_USAGE: dict[str, int] = {}


def _disk_usage(work: Path) -> dict[str, int]:
    """Run 2 trials into a roomy tmpfs; what each file takes on it (bytes of allocated blocks)."""
    if _USAGE:
        return _USAGE
    mnt = work / "probe"
    mnt.mkdir(parents=True, exist_ok=True)
    out = work / "usage.json"
    script = ("import json,os,sys;d=sys.argv[1];"
              "json.dump({n: os.stat(os.path.join(d,n)).st_blocks*512 for n in os.listdir(d)},open(sys.argv[2],'w'))")
    inner = (f"mount -t tmpfs -o size=64m none {_q(str(mnt))} || exit 97; "
             f"{_q(PY)} -m squeezelab collect --agent pi --trials 2 --quiet --out {_q(str(mnt / 'ds'))} "
             f">/dev/null 2>&1; {_q(PY)} -c {_q(script)} {_q(str(mnt / 'ds'))} {_q(str(out))}")
    subprocess.run(["unshare", "-m", "sh", "-c", inner], check=False, capture_output=True, text=True, timeout=300)
    if out.exists():
        _USAGE.update(json.loads(out.read_text()))
    return _USAGE


def row_disk_full_trial(work: Path, quick: bool) -> Row:
    use = _disk_usage(work.parent)
    e0, e1 = use.get("episode_0000.hdf5"), use.get("episode_0001.hdf5")
    if not e0 or not e1:
        r = Row("disk_full_trial", "disk full mid-trial")
        r.error = "could not measure the trial files on a tmpfs (needs root: unshare -m, mount)"
        return r
    # the lock and the manifest (one page each), trial 0, half of trial 1
    size_k = (use.get(".lock", 4096) + use.get("manifest.json", 4096) + e0 + e1 // 2) // 1024
    row = _disk_row("disk_full_trial", f"disk full mid-trial (tmpfs {size_k} KiB: trial 0 fits, half of trial 1)",
                    work, size_k, trials=3)
    row.expect_lost = 1       # the trial the disk filled under: reported lost, never listed
    return row


def row_disk_full_manifest(work: Path, quick: bool) -> Row:
    use = _disk_usage(work.parent)
    e0 = use.get("episode_0000.hdf5")
    if not e0:
        r = Row("disk_full_manifest", "disk full at manifest time")
        r.error = "could not measure the trial files on a tmpfs (needs root: unshare -m, mount)"
        return r
    # exactly the lock, the run's first manifest and trial 0's file: the manifest's update after
    # trial 0 (a temp file, renamed over it) finds no free page
    # (+ 4 KiB: the output lock beside the folder, PARENT/.ds.lock, which the probe does not list)
    size_k = (4096 + use.get(".lock", 4096) + use.get("manifest.json", 4096) + e0) // 1024
    row = _disk_row("disk_full_manifest", f"disk full at manifest time (tmpfs {size_k} KiB: trial 0's file fits, "
                    f"the manifest update after it does not; then room again and the next start)", work, size_k,
                    trials=2, restart=True)
    if not any("manifest" in n for n in row.notes):
        row.notes.append("the manifest write did not fail at this size (the trial files' size changed?)")
    return row


# ---------------------------------------------------------------------------
# Signals, SIGKILL + restart, a second writer: ``squeezelab collect --realtime`` subprocesses
# ---------------------------------------------------------------------------


def _wait_for(cond: Callable[[], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return False


def _signal_row(name: str, sig: int, work: Path, twice: bool = False) -> Row:
    row = Row(name, f"{signal.Signals(sig).name} mid-trial (collect --realtime)"
              + (", and again 0.2 s later (abort at once)" if twice else ""))
    out = work / "ds"
    state = work / "state.json"
    cmd = _child_cmd(state, ["collect", "--agent", "pi", "--trials", "3", "--out", str(out), "--realtime",
                             "--quiet", *FAST_CLI])
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if not _wait_for(lambda: bool(list(out.glob(".episode_0000.hdf5.partial"))), 60):
        proc.kill()
        row.error = "no trial started within 60 s"
        return row
    time.sleep(1.5)
    t_sig = time.monotonic()
    proc.send_signal(sig)
    if twice:
        time.sleep(0.2)
        proc.send_signal(sig)
    try:
        stdout, stderr = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate()
        row.notes.append("did not exit within 60 s of the signal")
    row.wall_s = time.monotonic() - t0
    row.exit_code = proc.returncode
    st = json.loads(state.read_text()) if state.exists() else None
    stops = [s for s in (st or {}).get("stops", []) if s[1] is not None and s[0] is not None and s[0] >= t_sig - 0.2]
    detect = stops[0][0] if stops else None
    if detect is not None:
        row.detected_ms = (detect - t_sig) * 1e3
    info = inspect_folder(out)
    row.intact = info["intact"]
    row.files = describe_files(info)
    safe, how = child_safety(st, detect)
    first = info["files"][0] if info["files"] else {}
    row.end_state = f"{first.get('stop_reason', 'no file')}; {how}"
    row.safe = safe and first.get("stop_reason") == "interrupted"
    row.lost = _count_lost(stdout + stderr)
    if "Traceback" in stdout + stderr:
        row.notes.append("a traceback was printed")
    return row


def _count_lost(text: str) -> int:
    return sum(1 for ln in text.splitlines() if "lost:" in ln and "trial" in ln)


def row_sigint(work: Path, quick: bool) -> Row:
    return _signal_row("sigint", signal.SIGINT, work)


def row_sigterm(work: Path, quick: bool) -> Row:
    return _signal_row("sigterm", signal.SIGTERM, work)


def row_sighup(work: Path, quick: bool) -> Row:
    return _signal_row("sighup", signal.SIGHUP, work)


def row_sigint_twice(work: Path, quick: bool) -> Row:
    row = _signal_row("sigint_twice", signal.SIGINT, work, twice=True)
    row.notes.append("a second Ctrl-C aborts at once (session.drive): only the squeeze is released (one "
                     "bounded gripper command, protocol.emergency_release); the bottle stays where it is")
    if not row.error:
        import re

        m = re.search(r"opening ([0-9.]+)", row.end_state)
        released = m is not None and float(m.group(1)) >= _default_grasp() - 0.3
        row.safe = row.end_state.startswith("interrupted") and released
        if released:
            row.end_state = row.end_state.replace("squeeze NOT released; ", "") + " (squeeze released by the abort)"
        row.warn = "aborted at once as documented: the bottle is left inverted, the squeeze released"
    return row


def _default_grasp() -> float:
    from squeezelab.config import load_config

    return load_config(None).grasp_width_mm


def row_disk_full_start(work: Path, quick: bool) -> Row:
    row = _disk_row("disk_full_start", "disk full before the first trial (tmpfs 4 KiB: the lock fits, the manifest "
                    "does not)", work, 4, trials=2)
    return row


def _sigkill_row(name: str, work: Path, flush: list[str], kill_after: float) -> Row:
    row = Row(name, f"SIGKILL {kill_after:.1f} s into a trial (collect --realtime{' ' + ' '.join(flush) if flush else ''}), "
                    f"then the same command again")
    out = work / "ds"
    args = ["collect", "--agent", "pi", "--trials", "2", "--out", str(out), "--realtime", "--quiet", *FAST_CLI, *flush]
    t0 = time.monotonic()
    s1 = work / "state1.json"
    proc = subprocess.Popen(_child_cmd(s1, args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if not _wait_for(lambda: bool(list(out.glob(".episode_0000.hdf5.partial"))), 60):
        proc.kill()
        row.error = "no trial started within 60 s"
        return row
    time.sleep(kill_after)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    rc1 = proc.returncode
    left = sorted(p.name for p in out.iterdir())
    partial = out / ".episode_0000.hdf5.partial"
    partial_size = partial.stat().st_size if partial.exists() else 0
    drawn1 = [json.loads(ln) for ln in s1.with_suffix(".trials.jsonl").read_text().splitlines()] \
        if s1.with_suffix(".trials.jsonl").exists() else []
    # The same command again
    t1 = time.monotonic()
    s2 = work / "state2.json"
    p2 = subprocess.run(_child_cmd(s2, args), check=False, capture_output=True, text=True, timeout=180)
    t_restart = time.monotonic() - t1
    row.wall_s = time.monotonic() - t0
    row.exit_code = p2.returncode
    text = p2.stdout + p2.stderr
    info = inspect_folder(out)
    row.intact = info["intact"]
    row.files = describe_files(info)
    files = info["files"]
    rec = [f for f in files if f.get("recovered")]
    new = [f for f in files if not f.get("recovered")]
    parts = [f"killed: rc {rc1}, left {', '.join(left)} (partial {partial_size} B)"]
    if rec:
        parts.append(f"restart recovered {rec[0]['file']} ({rec[0]['stop_reason']}, complete={rec[0]['complete']}, "
                     f"{rec[0]['steps']} steps)")
    elif info.get("lost_found"):
        parts.append(f"restart moved it to lost+found ({', '.join(info['lost_found'])}): the trial's data is lost")
    else:
        parts.append("restart: the partial was NOT handled")
    parts.append("new: " + ", ".join(f"{f['file']} {f.get('stop_reason')}" for f in new))
    # No duplicated draws: the new trials' draw (P_init - P_rest: in real time P_rest itself jitters)
    # against every draw the killed run made.
    old_d = [(d["trial"], d["p_init"] - d["p_rest"]) for d in drawn1 if d.get("p_init") is not None]
    new_d = [(f["file"], f["p_init"] - f["p_rest"]) for f in new]
    dup = [(name, x) for name, x in new_d if any(abs(x - y) < 1e-6 for _, y in old_d)]
    if dup:
        same_index = [name for name, x in dup if any(abs(x - y) < 1e-6 and name == f"episode_{i:04d}.hdf5"
                                                     for i, y in old_d)]
        parts.append(f"new trials repeat the killed run's draw(s) P_init - P_rest {[round(x, 1) for _, x in dup]} Pa"
                     + (f" (same index, {', '.join(same_index)}: the killed trial's data never reached the dataset)"
                        if same_index else ""))
    else:
        parts.append(f"new draws P_init - P_rest {[round(x, 1) for _, x in new_d]} Pa differ from the killed run's "
                     f"{[round(x, 1) for _, x in old_d]}")
    idx = sorted(int(f["file"].split("_")[1].split(".")[0]) for f in files)
    gapless = idx == list(range(len(idx)))
    parts.append("indices gapless" if gapless else f"indices {idx}")
    reported = "left by a run that died" in text
    if not reported:
        parts.append("the recovery was NOT reported")
    st2 = json.loads(s2.read_text()) if s2.exists() else None
    safe2, how2 = child_safety(st2, None)
    parts.append(f"restarted run: {how2}")
    row.end_state = "; ".join(parts)
    dup_in_dataset = bool(dup) and bool(rec)           # a duplicate only matters if the old trial is in the dataset
    row.safe = bool(rec or info.get("lost_found")) and not dup_in_dataset and gapless and reported and safe2
    row.lost = 0 if rec else (1 if drawn1 else 0)
    row.notes.append("SIGKILL cannot be handled: the squeeze stays applied until a person or the next start acts "
                     "(the next start opens the gripper first); this row checks the dataset")
    if not rec and info.get("lost_found"):
        row.warn = (f"the killed trial's {kill_after:.1f} s of data never reached the file: episodes.flush_every "
                    "(150 steps = 10 s) steps are buffered before the first write")
    row.notes.append(f"restart took {t_restart:.1f} s")
    return row


def row_sigkill_restart(work: Path, quick: bool) -> Row:
    return _sigkill_row("sigkill_restart", work, [], 1.5)


def row_sigkill_flushed(work: Path, quick: bool) -> Row:
    return _sigkill_row("sigkill_flushed", work, ["--set", "episodes.flush_every=15"], 2.5)


def row_second_writer(work: Path, quick: bool) -> Row:
    row = Row("second_writer", "a second collect into the same folder while the first runs")
    out = work / "ds"
    first = subprocess.Popen(_child_cmd(work / "state1.json", ["collect", "--agent", "pi", "--trials", "2",
                                                               "--out", str(out), "--realtime", "--quiet",
                                                               *FAST_CLI]),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if not _wait_for(lambda: (out / ".lock").exists() and (out / "manifest.json").exists(), 60):
        first.kill()
        row.error = "the first run did not start"
        return row
    t0 = time.monotonic()
    second = subprocess.run([PY, "-m", "squeezelab", "collect", "--agent", "pi", "--trials", "2",
                             "--out", str(out), "--quiet"], check=False, capture_output=True, text=True, timeout=120)
    t1 = time.monotonic()
    row.detected_ms = (t1 - t0) * 1e3
    msg = (second.stdout + second.stderr).strip().splitlines()
    named = f"pid {first.pid}" in (second.stdout + second.stderr)
    row.exit_code = second.returncode
    row.expect_exit = (2,)
    s1, e1 = first.communicate(timeout=120)
    info = inspect_folder(out)
    row.intact = info["intact"]
    row.files = describe_files(info)
    st = json.loads((work / "state1.json").read_text()) if (work / "state1.json").exists() else None
    safe, how = child_safety(st, None)
    line = next((m for m in msg if "busy" in m or "being written" in m), msg[-1] if msg else "")
    row.end_state = (f"second: rc {second.returncode}, {'names' if named else 'does NOT name'} the holder's pid; "
                     f"first: rc {first.returncode}, "
                     f"{', '.join(str(f.get('stop_reason')) for f in info['files'])}; {how}")
    row.notes.append(f"second said: {line[:160]}")
    row.safe = safe and named and first.returncode == 0
    row.lost = _count_lost(s1 + e1)
    if len(info["files"]) != 2:
        row.notes.append(f"{len(info['files'])} files, expected the first run's 2")
        row.intact = False
    return row


# ---------------------------------------------------------------------------
# The other writers: train, export, merge, view (subprocesses of the real CLI)
# ---------------------------------------------------------------------------

#: A tiny ACT (as ACTConfig.tiny, tests/fakes/act.py): a validation (best.pt) and a last.pt every 2 steps.
TINY_ACT = ["--set", "agents.act.dim_model=32", "--set", "agents.act.n_heads=2",
            "--set", "agents.act.dim_feedforward=64", "--set", "agents.act.n_encoder_layers=1",
            "--set", "agents.act.n_decoder_layers=1", "--set", "agents.act.n_vae_encoder_layers=1",
            "--set", "agents.act.latent_dim=4", "--set", "agents.act.batch_size=4", "--set", "agents.act.val_every=2",
            "--set", "agents.act.val_batches=1", "--set", "agents.act.save_every=2", "--set", "agents.act.dropout=0.0"]
SMALL_CAMERA = ["--set", "rig.camera.height=24", "--set", "rig.camera.width=32", "--set", "protocol.max_duration_s=12"]


def _cli(*args: str) -> list[str]:
    return [PY, "-m", "squeezelab", *args]


def _shared_data(work: Path, name: str, trials: int, extra: list[str], seed: int = 0) -> Path:
    """A dataset the rows below share (collected once per matrix run, beside the rows' folders)."""
    d = work.parent / f"_data_{name}"
    if not (d / "manifest.json").exists():
        shutil.rmtree(d, ignore_errors=True)
        p = subprocess.run(_cli("collect", "--agent", "pi", "--trials", str(trials), "--quiet", "--seed", str(seed),
                                "--out", str(d), *extra), check=False, capture_output=True, text=True, timeout=600)
        if p.returncode != 0:
            raise RuntimeError(f"could not collect the shared dataset {d}: {(p.stdout + p.stderr).strip()[-200:]}")
    return d


def _temporaries(out: Path) -> list[str]:
    """What a writer of ``out`` keeps beside it while it runs (its temporary), its lock aside."""
    if not out.parent.exists():
        return []
    return sorted(p.name for p in out.parent.iterdir()
                  if p.name.startswith("." + out.name) and not p.name.endswith(".lock"))


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") and not p.name.endswith(".lock")) \
        if folder.is_dir() else []


def _one_line(text: str) -> tuple[bool, str]:
    """(no traceback and at most two lines, the message) -- a failure is one line of our own."""
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return "Traceback" not in text and len(lines) <= 2, (lines[-1] if lines else "")[:160]


def _wait_fine(cond: Callable[[], bool], timeout: float, proc: subprocess.Popen | None = None) -> bool:
    """Poll every 5 ms (a save of last.pt lasts a few hundred ms); False on timeout or when ``proc`` ends."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.005)
    return False


def _checkpoints(ck: Path) -> tuple[dict[str, Any], list[str]]:
    """Each of best.pt / last.pt: its step, or why it does not load (squeezelab's loader, which checks the hash)."""
    from squeezelab.agents.act.checkpoint import CheckpointError, load_checkpoint

    got: dict[str, Any] = {}
    probs: list[str] = []
    for name in ("best.pt", "last.pt"):
        p = ck / name
        if not p.exists():
            continue
        try:
            got[name] = int(load_checkpoint(p).meta.get("step", -1))
        except CheckpointError as e:
            got[name] = None
            probs.append(str(e)[:160])
    left = _hidden(ck)
    if left:
        probs.append("left behind: " + ", ".join(left))
    return got, probs


def _ck_files(got: dict[str, Any], probs: list[str]) -> str:
    s = ", ".join(f"{n} step {v}" if v is not None else f"{n} DOES NOT LOAD" for n, v in got.items()) or "no checkpoint"
    return ("yes: " if not probs else "NO: ") + s + (" -- " + "; ".join(probs) if probs else "")


def row_train_sigkill(work: Path, quick: bool) -> Row:
    row = Row("train_sigkill", "SIGKILL half-way through train's second save of last.pt (tiny ACT, 4 steps, "
                               "saves every 2), then train --resume")
    data = _shared_data(work, "act", 3, SMALL_CAMERA)
    ck = work / "ck"
    t0 = time.monotonic()
    proc = subprocess.Popen(_cli("train", str(data), "--out", str(ck), "--steps", "4", "--quiet", *TINY_ACT),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    def saving() -> bool:        # last.pt is there (step 2), and the temporary of the next one is 1 MB on
        if not (ck / "last.pt").exists():
            return False
        for p in ck.iterdir():
            try:
                if p.name.startswith(".last.pt") and p.stat().st_size > 1_000_000:
                    return True
            except OSError:
                pass
        return False

    if not _wait_fine(saving, 300, proc):
        proc.kill()
        out = proc.communicate()[0]
        row.error = f"train never started to save last.pt (rc {proc.returncode}): {out.strip()[-160:]}"
        return row
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    left = sorted(p.name for p in ck.iterdir())
    sizes = {p.name: p.stat().st_size for p in ck.iterdir() if p.is_file()}
    before, _ = _checkpoints(ck)
    resume = bool(before)
    args = ["train", str(data), "--out", str(ck), "--steps", "4", "--quiet"]
    args += ["--resume"] if resume else TINY_ACT
    p2 = subprocess.run(_cli(*args), check=False, capture_output=True, text=True, timeout=600)
    row.wall_s = time.monotonic() - t0
    row.exit_code = p2.returncode
    got, probs = _checkpoints(ck)
    row.intact = not probs and "last.pt" in got and "best.pt" in got
    row.files = _ck_files(got, probs)
    row.safe = p2.returncode == 0 and got.get("last.pt") == 4
    row.lost = 0 if all(got.get(n) is not None for n in before) else 1
    tmp = [f"{n} ({sizes.get(n, 0) / 1e6:.0f} MB)" for n in left if n.startswith(".")]
    row.end_state = (f"killed: left {', '.join(left)}" + (f"; temporaries {', '.join(tmp)}" if tmp else "")
                     + f"; then {'train --resume' if resume else 'the same command'}: rc {p2.returncode}, "
                     f"last.pt at step {got.get('last.pt')}")
    if any(v is None for v in before.values()):       # a published checkpoint must survive the kill whole
        row.intact = False
        row.notes.append("after the kill: " + _ck_files(before, []))
    if p2.returncode != 0:
        row.notes.append(f"the restart said: {_one_line(p2.stdout + p2.stderr)[1]}")
    return row


def _train_signal_row(name: str, sig: int, work: Path) -> Row:
    row = Row(name, f"{signal.Signals(sig).name} during train (tiny ACT, 40 steps), after its first best.pt")
    data = _shared_data(work, "act", 3, SMALL_CAMERA)
    ck = work / "ck"
    t0 = time.monotonic()
    proc = subprocess.Popen(_cli("train", str(data), "--out", str(ck), "--steps", "40", "--quiet", *TINY_ACT),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if not _wait_fine(lambda: (ck / "best.pt").exists(), 300, proc):
        proc.kill()
        out = proc.communicate()[0]
        row.error = f"no best.pt within 300 s (rc {proc.returncode}): {out.strip()[-160:]}"
        return row
    t_sig = time.monotonic()
    proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        row.notes.append("did not exit within 120 s of the signal")
    row.detected_ms = (time.monotonic() - t_sig) * 1e3
    row.wall_s = time.monotonic() - t0
    row.exit_code = proc.returncode
    got, probs = _checkpoints(ck)
    row.intact = not probs and got.get("last.pt") is not None
    row.files = _ck_files(got, probs)
    step = got.get("last.pt")
    row.safe = step is not None and 2 <= step < 40 and "Traceback" not in out
    row.lost = 0
    stopped = next((ln for ln in out.splitlines() if "stopped" in ln), "")
    row.end_state = f"rc {proc.returncode}; last.pt at step {step}; said: {stopped.strip()[:100] or out.strip()[-100:]}"
    if "Traceback" in out:
        row.notes.append("a traceback was printed")
    return row


def row_train_sigterm(work: Path, quick: bool) -> Row:
    return _train_signal_row("train_sigterm", signal.SIGTERM, work)


def row_train_sighup(work: Path, quick: bool) -> Row:
    return _train_signal_row("train_sighup", signal.SIGHUP, work)


def _writer_cmd(kind: str, out: Path, work: Path) -> list[str]:
    a = _shared_data(work, "a", 6, [])
    if kind == "export":
        return _cli("export", str(a), "--format", "act", "--out", str(out))
    b = _shared_data(work, "b", 3, [], seed=1)
    return _cli("merge", str(a), str(b), "--out", str(out))


def _check_artefact(kind: str, out: Path) -> list[str]:
    """The finished export or merge: trial files that open, and nothing of a run left beside it."""
    import h5py

    probs = []
    files = sorted(out.glob("episode_*.hdf5")) if out.is_dir() else []
    if not files:
        probs.append(f"no trial files in {out.name}")
    for p in files:
        try:
            with h5py.File(p, "r", locking=False):
                pass
        except OSError as e:
            probs.append(f"{p.name} does not open ({str(e)[:60]})")
    left = _temporaries(out) + _hidden(out)
    if left:
        probs.append("left behind: " + ", ".join(left))
    return probs


def _killed_writer_row(kind: str, work: Path) -> Row:
    what = "export --format act of 6 trials" if kind == "export" else "merge of 6 + 3 trials"
    row = Row(f"{kind}_sigkill", f"SIGKILL during {kind} ({what}), once its temporary is there; then the same "
                                 f"command again")
    out = work / "out"
    cmd = _writer_cmd(kind, out, work)
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = _wait_fine(lambda: bool(_temporaries(out)), 120, proc)
    if not seen:
        proc.wait(timeout=120)
        row.error = f"{kind} finished (rc {proc.returncode}) before its temporary was seen: nothing to kill"
        return row
    time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    temps = _temporaries(out)
    final_after_kill = out.exists()
    p2 = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=600)
    row.wall_s = time.monotonic() - t0
    row.exit_code = p2.returncode
    probs = _check_artefact(kind, out)
    row.intact = not final_after_kill and not probs
    row.files = ("yes" if row.intact else "NO") + f": {len(list(out.glob('episode_*.hdf5')))} file(s)" + \
        (" -- " + "; ".join(probs) if probs else "")
    row.safe = not final_after_kill and p2.returncode == 0
    row.lost = 0
    under = "SOMETHING under the final name" if final_after_kill else "nothing under the final name"
    row.end_state = (f"killed (rc {proc.returncode}): {under}"
                     f", left {', '.join(temps) or 'nothing'} beside it; the same command again: rc {p2.returncode}"
                     + (", the temporary cleaned" if temps and not _temporaries(out) else ""))
    if p2.returncode != 0:
        row.notes.append(f"the second run said: {_one_line(p2.stdout + p2.stderr)[1]}")
    return row


def _busy_writer_row(kind: str, work: Path) -> Row:
    also = " and a collect into its --out" if kind == "merge" else ""
    row = Row(f"{kind}_second", f"a second {kind} into the same --out while the first runs{also}; then {kind} into "
                                f"the finished folder without --overwrite", expect_exit=(2,))
    # detected after: the life of the refused second run
    out = work / "out"
    cmd = _writer_cmd(kind, out, work)
    t0 = time.monotonic()
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if not _wait_fine(lambda: bool(_temporaries(out)), 120, first):
        first.wait(timeout=120)
        row.error = f"the first {kind} finished (rc {first.returncode}) before the second could start"
        return row
    # The first is paused while it holds its lock (its temporary is there): the rivals meet it
    # mid-run however fast it is on this machine, then it goes on.
    os.kill(first.pid, signal.SIGSTOP)
    try:
        t1 = time.monotonic()
        second = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300)
        row.detected_ms = (time.monotonic() - t1) * 1e3
        rivals = [("second " + kind, second)]
        if kind == "merge":
            coll = subprocess.run(_cli("collect", "--agent", "pi", "--trials", "1", "--quiet", "--out", str(out)),
                                  check=False, capture_output=True, text=True, timeout=300)
            rivals.append(("collect", coll))
    finally:
        os.kill(first.pid, signal.SIGCONT)
    out1 = first.communicate(timeout=300)[0]
    third = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300)
    row.wall_s = time.monotonic() - t0
    probs = _check_artefact(kind, out)
    n = len(list(out.glob("episode_*.hdf5")))
    want_n = 6 if kind == "export" else 9
    if n != want_n:
        probs.append(f"{n} trial files, the first {kind}'s {want_n} expected")
    row.intact = not probs
    row.files = ("yes" if row.intact else "NO") + f": {n} file(s)" + (" -- " + "; ".join(probs) if probs else "")
    parts = []
    ok = first.returncode == 0 and third.returncode == 2
    for what, p in rivals:
        text = p.stdout + p.stderr
        named = f"pid {first.pid}" in text
        one, line = _one_line(text)
        parts.append(f"{what}: rc {p.returncode}, {'names' if named else 'does NOT name'} the holder")
        row.notes.append(f"{what} said: {line}")
        ok = ok and p.returncode == 2 and named and one
    one3, line3 = _one_line(third.stdout + third.stderr)
    row.notes.append(f"{kind} into the finished folder said: {line3}")
    parts.append(f"first (paused meanwhile): rc {first.returncode}")
    parts.append(f"{kind} into the finished folder: rc {third.returncode}")
    row.end_state = "; ".join(parts)
    row.exit_code = max([p.returncode for _, p in rivals] + [third.returncode])
    row.safe = ok and one3
    row.lost = 0
    if "Traceback" in out1:
        row.notes.append("the first printed a traceback")
    return row


def row_export_sigkill(work: Path, quick: bool) -> Row:
    return _killed_writer_row("export", work)


def row_export_second(work: Path, quick: bool) -> Row:
    return _busy_writer_row("export", work)


def row_merge_sigkill(work: Path, quick: bool) -> Row:
    return _killed_writer_row("merge", work)


def row_merge_second(work: Path, quick: bool) -> Row:
    return _busy_writer_row("merge", work)


def row_view_disk_full(work: Path, quick: bool) -> Row:
    row = Row("view_disk_full", "view --save on a full disk (tmpfs 256 KiB, a 72x96 trial of ~4.7 MB)",
              expect_exit=(1,))
    a = _shared_data(work, "a", 6, [])
    trial = sorted(a.glob("episode_*.hdf5"))[0]
    mnt = work / "mnt"
    mnt.mkdir(parents=True, exist_ok=True)
    log = work / "log.txt"
    listing = work / "listing.txt"
    rrd = mnt / "trial.rrd"
    inner = (f"mount -t tmpfs -o size=256k none {_q(str(mnt))} || exit 97; "
             f"{' '.join(map(_q, _cli('view', str(trial), '--save', str(rrd))))} >{_q(str(log))} 2>&1; rc=$?; "
             f"ls -A {_q(str(mnt))} >{_q(str(listing))}; exit $rc")
    t0 = time.monotonic()
    p = subprocess.run(["unshare", "-m", "sh", "-c", inner], check=False, capture_output=True, text=True, timeout=300)
    row.wall_s = time.monotonic() - t0
    if p.returncode == 97:
        row.error = "mount not permitted (needs root and unshare -m)"
        return row
    text = log.read_text() if log.exists() else ""
    left = [ln for ln in (listing.read_text().split() if listing.exists() else [])]
    row.exit_code = p.returncode
    one, line = _one_line(text)
    row.intact = "trial.rrd" not in left and not [n for n in left if n.startswith(".") and not n.endswith(".lock")]
    row.files = ("yes" if row.intact else "NO") + f": on the disk: {', '.join(left) or 'nothing'}"
    row.safe = one and rrd.name in line            # one line of our own, naming the file
    row.lost = 0
    row.end_state = f"rc {p.returncode}; said: {line}" + ("" if one else " (NOT one line)")
    if "Traceback" in text:
        row.notes.append("a traceback was printed")
    return row


# ---------------------------------------------------------------------------
# Rows with a real driver against its wire-level fake (real-time clock)
# ---------------------------------------------------------------------------


def row_kern_garbage(work: Path, quick: bool) -> Row:
    import random

    from fakes.fake_kern import FakeKernScale
    from squeezelab.agents.registry import make_agent

    row = Row("kern_garbage", "Kern scale (real driver, pty fake): serial garbage and Error lines for 1 s")
    world_ref: dict[str, Any] = {}

    def weight() -> float:
        w = world_ref.get("world")
        return 0.0 if w is None else w.pan_g + w.impact_g

    rng = random.Random(7)
    with FakeKernScale(rate_hz=8.0, weight=weight) as fake:
        cfg = cfg_of(SHORT + ["rig.scale.driver=kern", f"rig.scale.port={fake.port}"])
        w = Watch()
        stop_junk = {"t": math.inf}

        def setup(rig: Any) -> None:
            world_ref["world"] = rig.engine.world

        def inject() -> None:
            end = time.monotonic() + 1.0
            stop_junk["t"] = end

            async def junk() -> None:
                while time.monotonic() < end:
                    fake.inject(bytes(rng.randrange(256) for _ in range(rng.randrange(3, 40))))
                    fake.inject(b"M+   99999.9 g \r\n"[:rng.randrange(4, 17)])   # a cut line
                    fake.error(1)
                    await asyncio.sleep(0.03)

            w.rig.tasks.append(asyncio.get_running_loop().create_task(junk()))

        outcome = asyncio.run(run_inprocess(cfg, make_agent("pi", cfg), work / "ds", trials=1, watch=w,
                                            inject_at=regulating_for(0.3), inject=inject, setup=setup))
        drops = w.rig.scale.weight.dropped if w.rig is not None else None
        reasons = dict(w.rig.scale.weight.drop_reasons) if w.rig is not None else {}
    finish_row(row, w, outcome, cfg, work / "ds", expect_stop="")
    info = inspect_folder(work / "ds")
    sent = {round(g, 4) for g, _ in fake.sent}
    from squeezelab.episodes import list_episodes, read_episode

    bad = 0
    for p in list_episodes(work / "ds"):
        ep = read_episode(p, gripper=False)
        bad += sum(1 for g in ep.scale_weight if round(float(g), 4) not in sent)
    first = outcome.status.results[0] if outcome.status.results else None
    ok_stop = first is not None and first.stop_reason in ("timeout", "scale", "w_min")
    row.safe = bool(row.safe) and ok_stop and bad == 0
    row.detected_ms = None
    row.notes.append(f"driver dropped {drops} input(s) {reasons}; {bad} recorded reading(s) not sent by the scale")
    if not ok_stop:
        row.notes.append("garbage alone ended the trial")
    del info
    return row


def row_kern_cut(work: Path, quick: bool) -> Row:
    from fakes.fake_kern import FakeKernScale
    from squeezelab.agents.registry import make_agent

    row = Row("kern_cut", "Kern scale (real driver, pty fake): cable cut mid-trial, back after 3 s")
    world_ref: dict[str, Any] = {}

    def weight() -> float:
        w = world_ref.get("world")
        return 0.0 if w is None else w.pan_g + w.impact_g

    with FakeKernScale(rate_hz=8.0, weight=weight) as fake:
        cfg = cfg_of(SHORT + ["rig.scale.driver=kern", f"rig.scale.port={fake.port}"])
        w = Watch()

        def setup(rig: Any) -> None:
            world_ref["world"] = rig.engine.world

        def inject() -> None:
            fake.unplug()

            async def later() -> None:
                await asyncio.sleep(3.0)
                fake.replug()

            w.rig.tasks.append(asyncio.get_running_loop().create_task(later()))

        outcome = asyncio.run(run_inprocess(cfg, make_agent("pi", cfg), work / "ds", trials=2, watch=w,
                                            inject_at=regulating_for(0.3), inject=inject, setup=setup))
    finish_row(row, w, outcome, cfg, work / "ds")
    row.notes.append(f"scale stale_after_s = {cfg.rig.scale.stale_after_s}")
    return row


def row_gripper_keepalive(work: Path, quick: bool) -> Row:
    from fakes.fake_bks import FakeBKS
    from squeezelab.agents.registry import make_agent

    row = Row("gripper_keepalive", "Schunk EGK (real driver, Modbus fake): keep-alive lost -- the line goes "
                                   "silent for 1.5 s mid-trial")
    w = Watch()
    holder: dict[str, Any] = {}

    async def main() -> Any:
        fake = await FakeBKS(comm_timeout_s=0.2, start_pos=10.0).start()
        holder["fake"] = fake
        try:
            cfg = cfg_of(SHORT + ["rig.gripper.driver=schunk", f"rig.gripper.port={fake.url}",
                                  "rig.gripper.timeout_s=0.25", "rig.gripper.retries=0",
                                  "rig.gripper.connect_timeout_s=5.0", "rig.gripper.stale_after_s=0.5"])
            holder["cfg"] = cfg

            def inject() -> None:
                fake.silent = True

                async def later() -> None:
                    await asyncio.sleep(1.5)
                    fake.silent = False

                w.rig.tasks.append(asyncio.get_running_loop().create_task(later()))

            return await run_inprocess(cfg, make_agent("pi", cfg), work / "ds", trials=2, watch=w,
                                       inject_at=regulating_for(0.3), inject=inject)
        finally:
            await fake.stop()

    outcome = asyncio.run(main())
    fake = holder["fake"]
    finish_row(row, w, outcome, holder["cfg"], work / "ds", world_orient=True)
    row.notes.append(f"fake: comm losses {fake.comm_losses}, err_code 0x{fake.err_code:02x}, "
                     f"ACKs {sum(1 for c in fake.commands if c == 0x8B)}; the release can only reach the module "
                     f"once the line is back (a real EGK stops on ERR_COMM_LOST and holds its position)")
    return row


def row_ur3_hang(work: Path, quick: bool) -> Row:
    from fakes.fake_rtde import FakeURController
    from squeezelab.agents.registry import make_agent

    row = Row("ur3_hang", "UR3 (real driver, ur_rtde child vs fake controller): the arm process is frozen "
                          "(SIGSTOP) mid-trial")
    ctl = None
    for _ in range(5):
        try:
            ctl = FakeURController().start()
            break
        except OSError as e:
            if e.errno != errno.EADDRINUSE:
                raise
    if ctl is None:
        row.error = "no free loopback address for the fake UR controller"
        return row
    w = Watch()
    try:
        cfg = cfg_of(SHORT + ["rig.arm.driver=ur3", f"rig.arm.host={ctl.host}", "rig.arm.speed=0.5",
                              "rig.arm.heartbeat_timeout_s=1.5", "rig.arm.command_timeout_s=3.0",
                              "rig.arm.state_hz=20.0"])

        def setup(rig: Any) -> None:
            # The simulated bottle turns with the real arm (the world has no arm of its own).
            arm, world = rig.arm, rig.engine.world
            orig = arm.move

            async def move(pose: str, progress: Any = None) -> None:
                inverted = pose == "inverted"
                if (world.orient > 0.5) != inverted or getattr(arm, "_sim_pose", None) != pose:
                    now = rig.engine.sync()
                    if (world.orient > 0.5) != inverted and pose in ("inverted", "upright", "holder"):
                        world.turn(now, 0.3, inverted=inverted)
                await orig(pose, progress)
                arm._sim_pose = pose
                arm.pose = pose

            arm.move = move

        def inject() -> None:
            pid = w.rig.arm.pid
            row.notes.append(f"SIGSTOP to arm process pid {pid}")
            os.kill(pid, signal.SIGSTOP)

        outcome = asyncio.run(run_inprocess(cfg, make_agent("pi", cfg), work / "ds", trials=2, watch=w,
                                            inject_at=regulating_for(0.3), inject=inject, setup=setup))
        restarts = getattr(w.rig.arm, "restarts", None)
    finally:
        ctl.close()
    finish_row(row, w, outcome, cfg, work / "ds")
    row.notes.append(f"arm process restarts: {restarts}")
    return row


# ---------------------------------------------------------------------------
# The matrix
# ---------------------------------------------------------------------------

ROWS: dict[str, Callable[[Path, bool], Row]] = {
    "ble_drop": row_ble_drop,
    "stale_scale": row_stale_scale,
    "trigger_unplugged": row_trigger_unplugged,
    "kern_garbage": row_kern_garbage,
    "kern_cut": row_kern_cut,
    "gripper_keepalive": row_gripper_keepalive,
    "ur3_hang": row_ur3_hang,
    "policy_exception": row_policy_exception,
    "policy_nan": row_policy_nan,
    "policy_slow": row_policy_slow,
    "disk_full_trial": row_disk_full_trial,
    "disk_full_manifest": row_disk_full_manifest,
    "disk_full_start": row_disk_full_start,
    "sigint": row_sigint,
    "sigterm": row_sigterm,
    "sighup": row_sighup,
    "sigint_twice": row_sigint_twice,
    "sigkill_restart": row_sigkill_restart,
    "sigkill_flushed": row_sigkill_flushed,
    "second_writer": row_second_writer,
    "train_sigkill": row_train_sigkill,
    "train_sigterm": row_train_sigterm,
    "train_sighup": row_train_sighup,
    "export_sigkill": row_export_sigkill,
    "export_second": row_export_second,
    "merge_sigkill": row_merge_sigkill,
    "merge_second": row_merge_second,
    "view_disk_full": row_view_disk_full,
}
#: --quick: the in-process simulated rows and one signal (about 20 s)
QUICK = ("ble_drop", "stale_scale", "trigger_unplugged", "policy_exception", "policy_nan", "sigterm",
         "second_writer")


def run_row(name: str, work: Path, quick: bool) -> Row:
    d = work / name
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    t0 = time.monotonic()
    try:
        row = ROWS[name](d, quick)
    except Exception as e:  # noqa: BLE001 - a row that breaks is reported, the matrix goes on
        row = Row(name, name, error=f"{type(e).__name__}: {e}")
        row.notes.append(traceback.format_exc(limit=6))
    if not row.wall_s:
        row.wall_s = time.monotonic() - t0
    return row


def table(rows: list[Row]) -> str:
    head = ["fault", "detected after (ms)", "end state", "files intact", "trials lost", "exit", "result"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        det = "—" if r.detected_ms is None else f"{r.detected_ms:.0f}"
        res = ("PASS" + (f" (warning: {r.warn})" if r.warn else "")) if r.passed else \
            ("ERROR: " + r.error if r.error else "FAIL" + (f": {r.warn}" if r.warn else ""))
        cells = [f"**{r.name}**: {r.fault}", det, r.end_state, r.files,
                 "—" if r.lost is None else str(r.lost) + (f" (want {r.expect_lost})" if r.expect_lost else ""),
                 "—" if r.exit_code is None else f"{r.exit_code} (want {'/'.join(map(str, r.expect_exit))})", res]
        lines.append("| " + " | ".join(c.replace("|", "/").replace("\n", " ") for c in cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)}")
    ap.add_argument("--only", help="comma-separated row names: " + ", ".join(ROWS))
    ap.add_argument("--json", type=Path, help="write the rows as JSON here")
    ap.add_argument("--keep", type=Path, help="work folder to keep (default: a temporary one, removed)")
    ap.add_argument("--inspect", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--child-cli", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.inspect is not None:
        print(json.dumps(inspect_folder(a.inspect)))
        return 0
    if a.child_cli is not None:
        rest = a.rest[1:] if a.rest and a.rest[0] == "--" else a.rest
        return _cli_child(rest, a.child_cli)
    names = list(ROWS)
    if a.quick:
        names = list(QUICK)
    if a.only:
        names = [n.strip() for n in a.only.split(",") if n.strip()]
        unknown = [n for n in names if n not in ROWS]
        if unknown:
            ap.error(f"unknown row(s) {', '.join(unknown)} (known: {', '.join(ROWS)})")
    import logging

    logging.basicConfig(level=logging.CRITICAL)
    work = a.keep or Path(tempfile.mkdtemp(prefix="squeezelab-faults-"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        for n in names:
            r = run_row(n, work, a.quick)
            rows.append(r)
            print(f"{'PASS' if r.passed else 'FAIL'} {n} ({r.wall_s:.1f} s)", file=sys.stderr, flush=True)
    finally:
        if a.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    print(table(rows))
    for r in rows:
        for n in r.notes:
            print(f"  {r.name}: {n}")
    if a.json:
        a.json.write_text(json.dumps([{**r.__dict__, "passed": r.passed} for r in rows], indent=1, default=str))
    return 0 if all(r.passed for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
