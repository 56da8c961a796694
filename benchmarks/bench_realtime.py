"""Real-time pacing: the control loop at 15 Hz on the wall clock, frames being written.

Runs `collect --agent pi --realtime` on the simulated rig (camera frames written by the background
writer) until about `--seconds` of control ticks have been recorded, then reads every trial's
/timing datasets and reports |actual - scheduled| per tick and the overruns.
Target: p99 <= 0.25 ms, zero overruns.  With --check, exits 1 when missed.

    .venv/bin/python benchmarks/bench_realtime.py [--seconds 120] [--display] [--check]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np

from squeezelab.agents.registry import make_agent
from squeezelab.config import load_config
from squeezelab.episodes import TIMING_ACTUAL, TIMING_SCHEDULED, TIMING_TICK, list_episodes
from squeezelab.session import run_collection


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0, help="seconds of 15 Hz control to measure")
    ap.add_argument("--display", action="store_true", help="with the rich live display running")
    ap.add_argument("--rt-priority", type=int, default=0, help="rig.rt_priority (SCHED_FIFO; needs root)")
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--verbose", "-v", action="store_true", help="list the late ticks")
    a = ap.parse_args()
    # Ordinary PI trials (about 20 s of 15 Hz control each) until --seconds of ticks are recorded;
    # the arm moves between them are shortened, they are not what is measured.
    cfg = load_config(None, sets=[
        "rig.clock=realtime", "sim.devices.arm.grasp_s=0.5", "sim.devices.arm.lift_s=0.5",
        "sim.devices.arm.turn_s=0.5", "sim.devices.arm.place_s=0.5", "protocol.settle_s=0.5",
        "protocol.equalise_s=0.3", f"rig.rt_priority={a.rt_priority}",
    ])
    trials = int(a.seconds / 17.0) + 1
    out = Path(tempfile.mkdtemp(prefix="bench-rt-"))
    try:
        console = None
        if a.display:
            from rich.console import Console
            console = Console(stderr=True)
        agent = make_agent("pi", cfg)
        o = asyncio.run(run_collection(cfg, agent, out, trials=trials, bottles=None, live=a.display, console=console))
        late, ticks, frames = [], 0, 0
        for p in list_episodes(out):
            with h5py.File(p, "r") as f:
                lt = np.abs(f[TIMING_ACTUAL][...] - f[TIMING_SCHEDULED][...])
                late.append(lt)
                if a.verbose:
                    print("late ticks (>0.25 ms):", [(int(i), round(float(x) * 1e3, 2)) for i, x in zip(f[TIMING_TICK][...], lt) if x > 2.5e-4])
                ticks += f[TIMING_TICK].shape[0]
                frames += f["observations/images/wrist"].shape[0]
        late_ms = np.concatenate(late) * 1e3
    finally:
        shutil.rmtree(out, ignore_errors=True)
    p50, p99, mx = np.percentile(late_ms, 50), np.percentile(late_ms, 99), late_ms.max()
    hit = p99 <= 0.25 and o.overruns == 0
    print(f"# real-time pacing at 15 Hz, {ticks} ticks ({ticks / 15:.0f} s) in {trials} PI trials, {frames} frames written, "
          f"display {'on' if a.display else 'off'}; {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    print(f"|actual - scheduled|: p50 {p50:.3f} ms, p99 {p99:.3f} ms, max {mx:.3f} ms; "
          f"overruns {o.overruns}   target p99 <= 0.25 ms, 0 overruns: "
          f"{'met' if hit else 'MISSED'}")
    return 0 if hit or not a.check else 1


if __name__ == "__main__":
    sys.exit(main())
