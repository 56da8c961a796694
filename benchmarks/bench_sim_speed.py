"""Simulator speed: simulated seconds per wall second for `squeezelab collect --agent pi`.

Runs the real collection path (protocol, loop, simulator, background writer, HDF5 files) twice:
with the wrist camera at the default size, and without a camera.  Targets on the project's 2-core
machine: >= 100x with frames, >= 1000x without.  Prints its figures; with --check, exits 1 when a
target is missed.

    .venv/bin/python benchmarks/bench_sim_speed.py [--trials 16] [--check]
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

from squeezelab.agents.registry import make_agent
from squeezelab.config import load_config
from squeezelab.session import run_collection

TARGETS = {"camera": 100.0, "no camera": 1000.0}


def run(label: str, overrides: dict, trials: int, repeats: int) -> dict:
    cfg = load_config(None, overrides=overrides)
    best = None
    for _ in range(repeats):
        out = Path(tempfile.mkdtemp(prefix="bench-sim-"))
        try:
            agent = make_agent("pi", cfg)
            w0, c0 = time.perf_counter(), time.process_time()
            o = asyncio.run(run_collection(cfg, agent, out, trials=trials, bottles=None, live=False))
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            size = sum(p.stat().st_size for p in out.iterdir())
        finally:
            shutil.rmtree(out, ignore_errors=True)
        r = {"label": label, "sim_s": o.sim_seconds, "wall_s": wall, "cpu_s": cpu,
             "trials": len(o.status.results), "mb": size / 1e6}
        if best is None or wall < best["wall_s"]:
            best = r
    best["ratio"] = best["sim_s"] / best["wall_s"]
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=2, help="best of N runs")
    ap.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    a = ap.parse_args()
    print(f"# simulator speed, collect --agent pi, {a.trials} trials, best of {a.repeats}; "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    results = [
        run("camera", {}, a.trials, a.repeats),
        run("no camera", {"rig.camera": {"driver": "none"}}, a.trials, a.repeats),
    ]
    ok = True
    for r in results:
        target = TARGETS[r["label"]]
        hit = r["ratio"] >= target
        ok &= hit
        print(f"{r['label']:>10}: {r['sim_s']:7.1f} simulated s in {r['wall_s']:6.2f} wall s "
              f"(cpu {r['cpu_s']:.2f} s) = {r['ratio']:6.0f}x   target >= {target:.0f}x: "
              f"{'met' if hit else 'MISSED'}   ({r['trials']} trials, {r['mb']:.1f} MB written)")
    return 0 if ok or not a.check else 1


if __name__ == "__main__":
    sys.exit(main())
