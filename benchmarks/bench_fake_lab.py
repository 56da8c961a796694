"""The real-driver path at 15 Hz: the fake lab's seven real drivers beside the simulated twins.

Runs the collection protocol twice on the wall clock, on the same machine, one after the other:

* **fake lab** -- the rig config ``squeezelab sim fake-lab`` writes (ble, kern, magtouch,
  realsense, schunk, ur3, gello: each real driver talking to its wire-level fake, the fakes fed
  by the simulated world), as written: the drivers' own staleness limits;
* **twins** -- the simulated rig (``data/rigs/sim.toml``) with ``rig.clock = "realtime"``: the
  simulator's twins of the same devices, paced on the wall clock.

``--trials`` PI trials and as many teleop trials each (the protocol's own timings).  Prints,
as markdown: the control loop's tick error |actual - scheduled| (p50, p99, max) and overruns
from the trial files' /timing datasets, the trials' ends, and for each device's main stream its
rate and the age of its latest sample, sampled at 15 Hz during the runs (p50, p99).  With
--check, exits 1 unless every fake-lab trial is complete with 0 overruns.

    .venv/bin/python benchmarks/bench_fake_lab.py [--trials 2] [--check]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from squeezelab.agents.registry import make_agent
from squeezelab.config import load_config
from squeezelab.episodes import TIMING_ACTUAL, TIMING_SCHEDULED, list_episodes, read_episode
from squeezelab.registry import KINDS
from squeezelab.session import run_collection

STREAM_KINDS = ("pressure", "scale", "tactile", "camera", "gripper", "arm", "trigger")


class Sampler:
    """Every 1/15 s: each device's main-stream age and rate (the arm: its state reports)."""

    def __init__(self) -> None:
        self.age: dict[str, list[float]] = {k: [] for k in STREAM_KINDS}
        self.rate: dict[str, list[float]] = {k: [] for k in STREAM_KINDS}
        self.driver: dict[str, str] = {}
        self._arm: dict[str, Any] = {}
        self.task: asyncio.Task | None = None

    def setup(self, rig: Any) -> None:
        self.rig = rig
        for k, d in rig.devices().items():
            self.driver[k] = d.driver
        self.task = asyncio.get_running_loop().create_task(self._run())

    async def _run(self) -> None:
        rig = self.rig
        while True:
            await asyncio.sleep(1 / 15)
            if not rig.tasks or not all(d.connected for d in rig.devices().values()):
                continue                    # not started yet, or closing: the streams are not running
            now = rig.clock.now()
            for kind, dev in rig.devices().items():
                if kind not in STREAM_KINDS:
                    continue
                if kind == "arm":
                    t = getattr(dev, "state_t", None)
                    if t is None:
                        continue
                    self.age[kind].append(now - t)
                    seq = dev.state_seq
                    prev = self._arm.get("prev")
                    if prev is not None and now > prev[0]:
                        self.rate[kind].append((seq - prev[1]) / (now - prev[0]))
                    self._arm["prev"] = (now, seq) if prev is None or now - prev[0] > 1.0 else prev
                    continue
                streams = dev.streams()
                if not streams:
                    continue
                s = streams[0]
                latest = s.latest()
                if latest is None:
                    continue
                self.age[kind].append(now - latest.t)
                self.rate[kind].append(s.rate_hz())

    def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()


async def run(cfg: Any, agent: str, trials: int, out: Path, sampler: Sampler) -> Any:
    attrs = {"operator": cfg.rig.trigger.WHO} if agent == "teleop" else {}
    try:
        return await run_collection(cfg, make_agent(agent, cfg), out, trials=trials, bottles=None, live=False,
                                    needs_trigger=agent == "teleop", agent_attrs=attrs, setup=sampler.setup)
    finally:
        sampler.stop()


def timing(out: Path) -> tuple[np.ndarray, list[str]]:
    late, ends = [], []
    for p in list_episodes(out):
        with h5py.File(p, "r") as f:
            late.append(np.abs(f[TIMING_ACTUAL][...] - f[TIMING_SCHEDULED][...]))
        ep = read_episode(p, gripper=False)
        ends.append(f"{ep.stop_reason}{'' if ep.complete else ' (incomplete)'}")
    return (np.concatenate(late) * 1e3 if late else np.zeros(0)), ends


def measure(name: str, cfg_for: Any, trials: int, root: Path) -> dict[str, Any]:
    res: dict[str, Any] = {"name": name, "overruns": 0, "late": [], "ends": [], "samplers": []}
    for agent in ("pi", "teleop"):
        cfg = cfg_for(agent)
        sampler = Sampler()
        out = root / f"{name}-{agent}"
        t0 = time.monotonic()
        o = asyncio.run(run(cfg, agent, trials, out, sampler))
        res[f"wall_{agent}"] = time.monotonic() - t0
        late, ends = timing(out)
        res["overruns"] += o.overruns
        res["late"].append(late)
        res["ends"] += [f"{agent} {e}" for e in ends]
        res["samplers"].append(sampler)
    res["late"] = np.concatenate(res["late"])
    return res


def stream_cells(res: dict[str, Any], kind: str) -> tuple[str, str]:
    ages, rates, driver = [], [], ""
    for s in res["samplers"]:
        ages += s.age[kind]
        rates += s.rate[kind]
        driver = driver or s.driver.get(kind, "")
    if not ages:
        return driver or "—", "—"
    a = np.array(ages) * 1e3
    r = float(np.median(rates)) if rates else 0.0
    p50, p99 = np.percentile(a, 50), np.percentile(a, 99)
    return driver, f"{r:.1f} Hz, age p50 {p50:.0f} / p99 {p99:.0f} / max {a.max():.0f} ms"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=2, help="PI trials, and as many teleop trials, per rig")
    ap.add_argument("--check", action="store_true")
    a = ap.parse_args()
    from squeezelab.sim.fakelab.lab import FakeLab

    root = Path(tempfile.mkdtemp(prefix="bench-fakelab-"))
    try:
        with FakeLab(root / "lab") as lab:
            lab_res = measure("fake lab", lambda agent: load_config(lab.config_path), a.trials, root)
            summary = lab.summary()
        twin_res = measure("twins", lambda agent: load_config(None, sets=["rig.clock=realtime"]), a.trials, root)
    finally:
        shutil.rmtree(root, ignore_errors=True)

    print(f"# 15 Hz on the wall clock: {a.trials} PI + {a.trials} teleop trials per rig; "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f} at the end\n")
    print("| | fake lab: 7 real drivers, wire-level fakes | simulated twins, real time |")
    print("|---|---|---|")
    print(f"| wall time, PI / teleop | {lab_res['wall_pi']:.0f} s / {lab_res['wall_teleop']:.0f} s | "
          f"{twin_res['wall_pi']:.0f} s / {twin_res['wall_teleop']:.0f} s |")
    cells = []
    for r in (lab_res, twin_res):
        late = r["late"]
        cells.append(f"p50 {np.percentile(late, 50):.3f} / p99 {np.percentile(late, 99):.3f} / "
                     f"max {late.max():.3f} ms ({len(late)} ticks)" if len(late) else "—")
    print(f"| tick error \\|actual − scheduled\\| | {cells[0]} | {cells[1]} |")
    print(f"| overruns | {lab_res['overruns']} | {twin_res['overruns']} |")
    print(f"| trials | {', '.join(lab_res['ends'])} | {', '.join(twin_res['ends'])} |")
    for kind in STREAM_KINDS:
        d1, c1 = stream_cells(lab_res, kind)
        d2, c2 = stream_cells(twin_res, kind)
        print(f"| {kind} (`{d1}` / `{d2}`) | {c1} | {c2} |")
    print("\nfake lab: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in summary.items()))
    ok = lab_res["overruns"] == 0 and all("incomplete" not in e and "fault" not in e for e in lab_res["ends"])
    return 0 if ok or not a.check else 1


if __name__ == "__main__":
    assert set(STREAM_KINDS) <= set(KINDS)
    sys.exit(main())
