"""ACT training throughput, squeezelab vs LeRobot 0.4.4, side by side on the same episodes.

    .venv/bin/python benchmarks/bench_act_vs_lerobot.py [--sizes 96x128,340x480] [--trials 4]
        [--steps 20] [--warmup 4] [--rounds 2] [--threads 2] [--data 96x128=DIR ...]

Needs the ``[act,export]`` extras here and LeRobot in its own environment
(``benchmarks/setup_lerobot_env.sh`` makes ``.venv-lerobot/``: lerobot 0.4.4 pins
torch < 2.11 and its torchvision does not load beside this project's torch).

For each camera size: PI trials are collected on the simulated rig (or taken
from ``--data``), exported with ``squeezelab export --format lerobot`` (LeRobot
v3.0, AV1/H.264 video), and then, in ``--rounds`` alternating rounds, each side
trains the same model (ACT, ResNet18, 51.6 M parameters, chunk 10, batch 8)
in a fresh process with ``--threads`` torch threads:

* squeezelab: ``squeezelab.training.act.train`` itself -- its loader (image
  cache, background batch thread), bf16 autocast where native (``auto``),
  fused AdamW, folded frozen batch norms; timed per step from its progress
  callback after ``--warmup`` steps;
* LeRobot: ``benchmarks/lerobot_act_steps.py`` in ``.venv-lerobot`` -- its
  ``LeRobotDataset`` (video decoded by its backend), its DataLoader defaults
  (4 workers), its processors and ACT optimiser preset and
  ``lerobot_train.update_policy``, at LeRobot's default fp32 and with bf16
  mixed precision.

Each side's figure is its best round (the machine is shared: the load average is
printed with every figure); the ratio is squeezelab over the faster LeRobot
setting.  Target: >= 2x.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET = 2.0


def load() -> str:
    return f"{os.getloadavg()[0]:.2f}"


def collect(out: Path, size: tuple[int, int], trials: int, seed: int) -> Path:
    from squeezelab.agents.registry import make_agent
    from squeezelab.config import load_config
    from squeezelab.session import run_collection

    cfg = load_config(None, overrides={"rig.camera.height": size[0], "rig.camera.width": size[1]})
    asyncio.run(run_collection(cfg, make_agent("pi", cfg), out, trials=trials, bottles=None, seed=seed,
                               console=None, live=False))
    return out


def ours(data: Path, steps: int, warmup: int, threads: int) -> dict:
    """Child mode: one squeezelab training run, per-step times from the progress callback."""
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    from rich.console import Console

    from squeezelab.agents.act.runtime import resolve_precision
    from squeezelab.config import ACTConfig
    from squeezelab.training.act import TrainOptions, train

    stamps: list[float] = []
    total = warmup + steps
    cfg = ACTConfig(steps=total, val_every=10 * total, save_every=10 * total, batch_size=8)
    with tempfile.TemporaryDirectory(dir=str(data.parent)) as tmp:
        t0 = time.perf_counter()
        r = train(TrainOptions(datasets=[data], out=Path(tmp) / "ck", cfg=cfg, quiet=True,
                               console=Console(file=open(os.devnull, "w")),
                               progress=lambda step, _n: stamps.append(time.perf_counter())))
        wall = time.perf_counter() - t0
    dt = np.diff(np.asarray(stamps))[warmup - 1:]
    compute = compute_only_s(r.model, cfg, data)
    return {"samples_per_s": 8 / float(dt.mean()), "s_per_step": float(dt.mean()), "compute_s": compute,
            "median_s_per_step": float(np.median(dt)), "parameters": sum(p.numel() for p in r.model.parameters()),
            "precision": resolve_precision(cfg.precision, torch.device("cpu")), "wall_s": wall,
            "threads": torch.get_num_threads()}


def compute_only_s(model, cfg, data: Path, steps: int = 3) -> float:
    """Seconds of one optimiser step of the trained model on a fixed batch held in memory: the
    model's own arithmetic (forward, loss, backward, clipping, AdamW), no loader -- the floor that
    no data pipeline can go under with these kernels."""
    import numpy as np
    import torch

    from squeezelab.training.act import _to, time_optimiser_steps
    from squeezelab.training.data import ChunkDataset, scan

    trials, _ = scan([data])
    ds = ChunkDataset(trials, cfg.chunk_size, trials[0].image_hw)
    batch = _to(ds.batch(np.arange(min(8, len(ds)))), torch.device("cpu"))
    return time_optimiser_steps(model, cfg, batch, torch.device("cpu"), steps)


def machine() -> str:
    from squeezelab.agents.act.runtime import cpu_native_bf16

    name = "?"
    try:
        for line in open("/proc/cpuinfo", encoding="utf-8"):
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name}, {os.cpu_count()} cores, native bf16: {'yes' if cpu_native_bf16() else 'no'}"


def run_child(cmd: list[str], env: dict | None = None, timeout: float = 1800) -> dict:
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode != 0 or not lines:
        tail = (r.stderr.strip().splitlines() or ["?"])[-1]
        raise RuntimeError(f"{' '.join(cmd[:3])} ... failed (rc {r.returncode}): {tail[:300]}")
    return json.loads(lines[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="96x128,340x480")
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--num-workers", type=int, default=4, help="LeRobot DataLoader workers (its default: 4)")
    ap.add_argument("--lerobot-precisions", default="fp32,bf16")
    ap.add_argument("--lerobot-python", default=str(ROOT / ".venv-lerobot" / "bin" / "python"))
    ap.add_argument("--data", action="append", default=[], help="SIZE=DIR: use these trials for SIZE")
    ap.add_argument("--work", default=None, help="folder for the datasets and exports (default: a temporary one)")
    ap.add_argument("--ours-child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.ours_child:
        print(json.dumps(ours(Path(args.ours_child), args.steps, args.warmup, args.threads)))
        return 0

    lr_py = Path(args.lerobot_python)
    if not lr_py.exists():
        print(f"no LeRobot environment at {lr_py}: run benchmarks/setup_lerobot_env.sh first", file=sys.stderr)
        return 2
    from squeezelab.export.lerobot import export_lerobot

    given = dict(d.split("=", 1) for d in args.data)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="act_vs_lerobot_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"load average {load()} (cores {os.cpu_count()}); threads {args.threads}; batch 8; "
          f"{args.warmup} warm-up + {args.steps} timed steps; {args.rounds} round(s); work folder {work}", flush=True)
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    results = []
    for text in args.sizes.split(","):
        size = tuple(int(v) for v in text.split("x"))
        label = f"{size[0]}x{size[1]}"
        data = Path(given[label]) if label in given else work / f"pi_{label}"
        if label not in given and not data.exists():
            t0 = time.perf_counter()
            collect(data, size, args.trials, seed=7)
            print(f"{label}: collected {args.trials} PI trials in {time.perf_counter() - t0:.0f} s", flush=True)
        export = work / f"lerobot_{label}"
        if not export.exists():
            e = export_lerobot([data], export, repo_id="squeezelab/bench")
            print(f"{label}: exported {e.episodes} episodes, {e.frames} frames ({e.codec}) in {e.seconds:.1f} s",
                  flush=True)
        best: dict[str, dict] = {}
        for rnd in range(args.rounds):
            runs = [("squeezelab", [sys.executable, __file__, "--ours-child", str(data), "--steps", str(args.steps),
                                    "--warmup", str(args.warmup), "--threads", str(args.threads)])]
            for prec in args.lerobot_precisions.split(","):
                runs.append((f"lerobot {prec}", [str(lr_py), str(ROOT / "benchmarks" / "lerobot_act_steps.py"),
                                                 str(export), "--steps", str(args.steps), "--warmup",
                                                 str(args.warmup), "--precision", prec, "--threads",
                                                 str(args.threads), "--num-workers", str(args.num_workers)]))
            for name, cmd in runs:
                before = load()
                r = run_child(cmd, env=env)
                r["load"] = f"{before}->{load()}"
                print(f"  {label} round {rnd + 1} {name:>14}: {r['samples_per_s']:6.2f} samples/s "
                      f"({r['s_per_step']:.3f} s/step, {r.get('parameters', 0) / 1e6:.1f} M parameters; "
                      f"load {r['load']})", flush=True)
                if name not in best or r["samples_per_s"] > best[name]["samples_per_s"]:
                    best[name] = r
        results.append((label, best))
    print()
    print(f"{'camera':>8} {'squeezelab':>11} " + " ".join(f"{'lerobot ' + p:>13}" for p in
                                                          args.lerobot_precisions.split(",")) + "   ratio  target")
    ok_all = True
    for label, best in results:
        us = best["squeezelab"]["samples_per_s"]
        theirs = [best[f"lerobot {p}"]["samples_per_s"] for p in args.lerobot_precisions.split(",")]
        ratio = us / max(theirs)
        ok = ratio >= TARGET
        ok_all &= ok
        print(f"{label:>8} {us:11.2f} " + " ".join(f"{t:13.2f}" for t in theirs)
              + f"   {ratio:5.2f}x  >= {TARGET:g}x: {'met' if ok else 'MISSED'}")
    print(f"(samples/s, best of {args.rounds} round(s), loader included; ratio over the faster LeRobot setting; "
          f"load average now {load()}; machine: {machine()})")
    if not ok_all:
        print("\nwhat limits it (seconds per step of 8 samples):")
        for label, best in results:
            us = best["squeezelab"]
            lr = max((best[f"lerobot {p}"] for p in args.lerobot_precisions.split(",")),
                     key=lambda r: r["samples_per_s"])
            ceiling = lr["s_per_step"] / us["compute_s"]
            print(f"  {label}: squeezelab {us['s_per_step']:.3f} s, of which the model's own arithmetic on a batch "
                  f"in memory {us['compute_s']:.3f} s ({us['precision']}); LeRobot {lr['s_per_step']:.3f} s "
                  f"(waiting for data {lr.get('data_s', float('nan')):.3f} s, update {lr.get('update_s', float('nan')):.3f} s, "
                  f"{lr['precision']}). Even a free loader gives at most {ceiling:.2f}x: "
                  + ("2x needs the same model's arithmetic to run faster than these oneDNN kernels do here."
                     if ceiling < TARGET else "the rest of our step is the loader: see the figures above."))
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
