"""ACT policy step latency on this machine: p50 / p99 of ``ACTAgent.act`` (preprocess + forward + postprocess).

    .venv/bin/python benchmarks/bench_act_latency.py [--steps 200] [--threads 2] [--checkpoint CKPT]

For each camera size (the paper's 340x480 and the simulator's 72x96) and
precision (fp32, bf16), builds the default-size ACT (random weights unless
``--checkpoint``: the compute does not depend on the values), warms up, then
times ``--steps`` control steps on distinct frames.  Also times 340x480
frames resized to an 85x120 model input (``squeezelab train --image-size
85x120``), and optionally ``torch.compile`` (``--compile``).

Targets at 340x480: p99 <= 20 ms, stretch <= 12 ms.  The bf16 actions are
compared with fp32's on the same frames; the tolerance is stated in
action-std units.  Where the CPU has no native bf16 (emulated by oneDNN,
many times slower), bf16 is timed over ``--emulated-steps`` steps only and
flagged.  The load average is printed: other processes on a 2-core machine
distort every figure.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

BF16_TOL_STD = 0.05     # bf16 actions must lie within this many action stds of fp32's


def build_agent(size, model_size, precision, threads, compile_, checkpoint):
    from squeezelab.agents.act.model import ACT, ModelSpec
    from squeezelab.agents.act.policy import ACTAgent
    from squeezelab.config import ACTConfig
    from squeezelab.episodes import QPOS_NAMES
    import torch

    if checkpoint:
        from squeezelab.agents.act.checkpoint import load_checkpoint
        from squeezelab.agents.act.policy import model_from_checkpoint

        ck = load_checkpoint(checkpoint)
        model, meta = model_from_checkpoint(ck), dict(ck.meta)
    else:
        torch.manual_seed(0)
        spec = ModelSpec.from_config(ACTConfig(), len(QPOS_NAMES), 1, model_size)
        model = ACT(spec)
        meta = {}
    meta["observation"] = {"image_height": size[0], "image_width": size[1], "state_names": list(QPOS_NAMES)}
    if tuple(model.spec.image_size) != tuple(model_size):
        spec = model.spec.__class__(**{**model.spec.__dict__, "image_size": tuple(model_size)})
        state = model.state_dict()
        model = ACT(spec)
        model.load_state_dict(state)
    return ACTAgent(model, meta, precision=precision, threads=threads, compile=compile_)


def frames(size, n, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
    out = []
    for k in range(n):
        img = np.roll(base, k, axis=1)
        out.append(img)
    return out


def run(agent, imgs, states, warmup):
    from squeezelab.agents.base import Observation

    def obs(k):
        return Observation(t=k / 15, width=float(states[k][0]), tactile=states[k][1:].reshape(4, 3),
                           pressure=float("nan"), image=imgs[k])

    for k in range(warmup):
        agent.act(obs(k % len(imgs)))
    agent.latencies.clear()
    acts = [agent.act(obs(k)) for k in range(len(imgs))]
    ms = np.asarray(agent.latencies) * 1e3
    return ms, np.asarray(acts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--emulated-steps", type=int, default=12, help="steps for bf16 without native bf16")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sizes", default="340x480,72x96")
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--no-resized", action="store_true", help="skip the 340x480 -> 85x120 row")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile (fp32)")
    ap.add_argument("--checkpoint", default=None)
    args = ap.parse_args()
    import torch

    from squeezelab.agents.act.runtime import cpu_native_bf16

    native = cpu_native_bf16()
    print(f"torch {torch.__version__}, {torch.backends.cpu.get_cpu_capability()}, native bf16: {native}, "
          f"threads {args.threads}, load average {os.getloadavg()[0]:.2f} (cores {os.cpu_count()})")
    rows = []
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",") if s]
    cases = [(s, s) for s in sizes]
    if not args.no_resized and (340, 480) in sizes:
        cases.append(((340, 480), (85, 120)))
    for size, model_size in cases:
        ref_actions = None
        all_imgs = frames(size, args.steps)
        all_states = np.random.default_rng(1).normal(0, 1, (args.steps, 13)).astype(np.float32)
        for prec in args.precisions.split(","):
            n = args.steps if (prec == "fp32" or native) else min(args.steps, args.emulated_steps)
            agent = build_agent(size, model_size, prec, args.threads, False, args.checkpoint)
            imgs, states = all_imgs[:n], all_states[:n]
            warm = args.warmup if n == args.steps else 2
            ms, acts = run(agent, imgs, states, warm)
            diff = ""
            if prec == "fp32":
                ref_actions = (imgs, states, acts)
            elif ref_actions is not None:
                m = len(acts)
                d = np.abs(acts - ref_actions[2][:m]).max()
                std = float(agent.model.action_std.abs().max())
                ok = d <= BF16_TOL_STD * std
                diff = f"max|bf16-fp32| {d:.2e} ({d / std:.3f} action std; tol {BF16_TOL_STD}: {'ok' if ok else 'FAIL'})"
            label = f"{size[0]}x{size[1]}" + (f"->{model_size[0]}x{model_size[1]}" if model_size != size else "")
            flag = "" if (prec == "fp32" or native) else " (emulated bf16)"
            line = (f"{label:>16} {prec}{flag}: p50 {np.percentile(ms, 50):7.1f} ms  p99 {np.percentile(ms, 99):7.1f} ms"
                    f"  (n={len(ms)})  {diff}")
            print(line, flush=True)
            rows.append((label, prec, np.percentile(ms, 50), np.percentile(ms, 99)))
        if args.compile:
            agent = build_agent(size, model_size, "fp32", args.threads, True, args.checkpoint)
            ms, _ = run(agent, all_imgs, all_states, args.warmup)
            print(f"{'':>16} fp32 torch.compile={'on' if agent.compiled else 'FAILED, eager'}: "
                  f"p50 {np.percentile(ms, 50):7.1f} ms  p99 {np.percentile(ms, 99):7.1f} ms  (n={len(ms)})", flush=True)
    for label, prec, p50, p99 in rows:
        if label == "340x480" and prec == "fp32":
            verdict = "meets stretch" if p99 <= 12 else "meets target" if p99 <= 20 else "MISSES the 20 ms target"
            print(f"340x480 fp32 p99 {p99:.1f} ms: {verdict}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
