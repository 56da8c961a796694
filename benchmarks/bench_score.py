"""Benchmark ``squeezelab score``: 1,000 simulated trials scored, target <= 5 s.

Synthesises realistic trial files through :class:`squeezelab.episodes.EpisodeWriter`
(the schema's own writer): ~300 control steps at 15 Hz each with 13-d qpos,
pressure, ages, actions, commanded width and timing; the scale at ~3.5 Hz; the
bottle's own pressure notifications at ~50 Hz; no images.  Four groups with the
paper's spreads (PI 30 ± 7, Teleop 126 ± 58, Π_PI 93 ± 30, Π_Teleop 144 ± 56 Pa),
in four dataset folders.  Writing them is not timed.

Then it times two things and prints their figures:
  * ``scoring.score_paths`` (find, read, score, group, compare, bootstrap), and
  * the whole command, ``squeezelab score DIR... --json`` run in-process with
    stdout sent to /dev/null; this is the number checked against the target.

    python benchmarks/bench_score.py                 # 1,000 trials in a temporary folder
    python benchmarks/bench_score.py --data /tmp/b   # keep (and reuse) the trial files
    python benchmarks/bench_score.py --check         # exit 1 when over the target
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from squeezelab.episodes import EpisodeWriter, StepRecord, episode_name, list_episodes

RATE_HZ = 15.0
SCALE_HZ = 3.5
BOTTLE_HZ = 50.0
P_REST = 101_890.0
SETPOINT = P_REST + 1200.0

# (folder, agent, trained_on, mean σ, sd σ): the paper's datasets.
GROUPS = (
    ("pi_train", "pi", None, 30.0, 7.0),
    ("teleop_train", "teleop", None, 126.0, 58.0),
    ("pi_policy_eval", "act", "pi", 93.0, 30.0),
    ("teleop_policy_eval", "act", "teleop", 144.0, 56.0),
)


def write_trial(path: Path, rng: np.random.Generator, index: int, agent: str, trained_on: str | None,
                target_sigma: float, steps: int) -> None:
    """One realistic trial: a transient for 2 s, then AR(1) pressure noise scaled so the
    trial's σ is about ``target_sigma``; the gripper closing ~0.6 mm/s; a steady flow."""
    t = np.arange(steps) / RATE_HZ
    ar = np.empty(steps)
    e = rng.normal(0.0, 1.0, steps)
    ar[0] = e[0]
    for k in range(1, steps):
        ar[k] = 0.85 * ar[k - 1] + e[k]
    after = t >= 2.0
    ar = (ar - ar[after].mean()) / ar[after].std()
    pressure = SETPOINT + target_sigma * ar
    pressure[~after] = P_REST + (SETPOINT + 400.0 - P_REST) * np.sin(np.pi / 2 * t[~after] / 2.0)
    width = 66.0 - 4.0 * np.minimum(t, 2.0) - 0.6 * np.maximum(t - 2.0, 0.0)
    taxels = rng.normal(0.0, 0.05, (steps, 12)) + np.linspace(0.5, 3.0, steps)[:, None]
    qpos = np.column_stack([width, taxels]).astype(np.float32)
    attrs = {
        "sim": True, "agent": agent, "p_rest": P_REST, "p_init": P_REST + rng.uniform(-2500, 2500),
        "setpoint": SETPOINT, "bottle": index // 8, "trial": index, "trial_in_bottle": index % 8 + 1,
        "seed": index, "rate_hz": RATE_HZ, "config": json.dumps({"bench": True}),
    }
    if trained_on is not None:
        attrs["trained_on"] = trained_on
    w = EpisodeWriter(path, attrs, image_shape=None, with_gripper=True,
                      with_trigger=(agent == "teleop"))
    for k in range(steps):
        w.append(StepRecord(
            t=float(t[k]), phase=1, qpos=qpos[k], image=None, pressure=float(pressure[k]),
            ages=(0.02, 0.01, 0.03, 0.0), action=-0.04, agent_action=-0.04, command_width=float(width[k]),
            tick=k, scheduled=float(t[k]), actual=float(t[k]) + 0.001, compute=0.004,
            trigger=0.5 if agent == "teleop" else None,
        ))
    duration = t[-1]
    st = np.arange(0.0, duration, 1.0 / SCALE_HZ) + rng.uniform(0, 0.05)
    flow = rng.uniform(1.0, 2.0)
    sw = np.round(np.maximum(0.0, flow * (st - 1.0) + rng.normal(0, 0.1 + target_sigma / 500, len(st))), 1)
    w.add_scale(st.tolist(), sw.tolist(), [True] * len(st))
    bt = np.arange(0.0, duration, 1.0 / BOTTLE_HZ)
    w.add_pressure(bt.tolist(), np.interp(bt, t, pressure).tolist())
    w.finish("scale", True)
    w.wait()


def synthesise(root: Path, trials: int, seed: int = 1) -> list[Path]:
    """Write ``trials`` trial files spread over the four group folders (reused when present)."""
    folders = [root / g[0] for g in GROUPS]
    per = [trials // len(GROUPS) + (1 if i < trials % len(GROUPS) else 0) for i in range(len(GROUPS))]
    if all(len(list_episodes(f)) == n for f, n in zip(folders, per)):
        return folders
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    for (name, agent, trained_on, mu, sd), folder, n in zip(GROUPS, folders, per):
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        for i in range(n):
            steps = int(rng.integers(260, 341))
            write_trial(folder / episode_name(i), rng, i, agent, trained_on, abs(rng.normal(mu, sd)) + 1.0, steps)
    print(f"wrote {trials} trial files in {time.perf_counter() - t0:.1f} s under {root}", file=sys.stderr)
    return folders


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--data", type=Path, default=None, help="folder for the trial files (kept and reused)")
    ap.add_argument("--target", type=float, default=5.0, help="seconds allowed for scoring every trial")
    ap.add_argument("--check", action="store_true", help="exit 1 when the command misses the target")
    args = ap.parse_args(argv)

    tmp = None
    root = args.data
    if root is None:
        tmp = tempfile.mkdtemp(prefix="bench_score_")
        root = Path(tmp)
    try:
        folders = synthesise(root, args.trials)
        size = sum(p.stat().st_size for f in folders for p in list_episodes(f))

        from squeezelab.cli import main as cli_main
        from squeezelab.scoring import score_paths

        t0 = time.perf_counter()
        rep = score_paths(folders)
        t_lib = time.perf_counter() - t0

        with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
            t0 = time.perf_counter()
            rc = cli_main(["score", *map(str, folders), "--json"])
            t_cli = time.perf_counter() - t0
        if rc != 0:
            print(f"squeezelab score exited {rc}", file=sys.stderr)
            return 1

        n = len(rep.trials)
        print(f"trials: {n} scored, {len(rep.left_out)} left out; {size / 1e6:.0f} MB of trial files")
        print(f"score_paths:                {t_lib:6.2f} s  {n / t_lib:7.0f} trials/s")
        print(f"squeezelab score --json:    {t_cli:6.2f} s  {n / t_cli:7.0f} trials/s  (target <= {args.target:g} s)")
        for g in rep.groups:
            print(f"  {g.key:<11} n {g.n:4d}  σ {g.mean:6.1f} ± {g.sd:5.1f} Pa")
        for p in rep.pairs:
            if {p.a, p.b} == {"act:pi", "act:teleop"}:
                print(f"  P[{p.a} better than {p.b}]: Gaussian {100 * p.gaussian_p:.1f} %, "
                      f"AUC {100 * p.auc:.1f} % [{100 * p.auc_lo:.1f}, {100 * p.auc_hi:.1f}]")
        ok = n == args.trials and t_cli <= args.target
        if not ok:
            print("MISSED the target" if t_cli > args.target else f"scored {n} of {args.trials} trials")
        return 1 if (args.check and not ok) else 0
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
