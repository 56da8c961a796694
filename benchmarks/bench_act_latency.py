"""ACT policy step latency and accuracy per runtime and precision: target vs measured.

    .venv/bin/python benchmarks/bench_act_latency.py --checkpoint CKPT [--checkpoint CKPT2 ...]
        [--steps 200] [--threads 2] [--runtimes torch,openvino] [--precisions fp32,bf16,int8]

The whole agent step is timed -- ``ACTAgent.act``: preprocessing, forward pass,
postprocessing -- after 10 warm-up steps, on the held-out (validation) frames
of the trials the checkpoint was trained on, cycled for ``--steps`` steps.  For
every runtime and precision the chunks are compared with torch fp32's on the
same held-out frames, in units of the action's std (tolerance 0.05).  OpenVINO
graphs are converted once and cached beside the checkpoint (the first run of a
checkpoint also times that).  Without ``--checkpoint`` a default-size model
with random weights is used on random frames (``--sizes``): timings only, the
accuracy needs trained weights.

Targets (issue 12; 2 threads): 340x480 p50 <= 12 ms and p99 <= 20 ms, 72x96
p50 <= 3 ms, every precision within 0.05 action std of torch fp32.  The load
average is printed with every row: other processes on a 2-core machine
distort every figure.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

TOL_STD = 0.05
TARGETS = {(340, 480): {"p50": 12.0, "p99": 20.0}, (72, 96): {"p50": 3.0}}


def _load() -> str:
    return f"{os.getloadavg()[0]:.2f}"


def frames_for(agent, n: int, seed: int = 0):
    """Held-out frames of the checkpoint's own data, else random ones."""
    from squeezelab.agents.act.ov_runtime import regulation_frames
    from squeezelab.agents.act.policy import _existing

    meta = agent.meta
    files = _existing(list(meta.get("val_trials", [])), meta.get("datasets", []))
    if files:
        images, states = regulation_frames(files, n, seed=seed)
        if len(images) and images.shape[1:3] == agent.camera_hw:
            return images, states, "held-out frames of the training data"
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (n, *agent.camera_hw, 3), dtype=np.uint8)
    states = rng.normal(0, 1, (n, 13)).astype(np.float32)
    return images, states, "random frames (no trained data)"


def make(args, source, runtime: str, precision: str):
    from squeezelab.agents.act.policy import ACTAgent

    if isinstance(source, str):
        return ACTAgent.from_checkpoint(source, runtime=runtime, precision=precision, threads=args.threads)
    model, meta = source
    return ACTAgent(model, meta, runtime=runtime, precision=precision, threads=args.threads)


def random_source(size):
    import torch

    from squeezelab.agents.act.model import ACT, ModelSpec
    from squeezelab.config import ACTConfig
    from squeezelab.episodes import QPOS_NAMES

    torch.manual_seed(0)
    model = ACT(ModelSpec.from_config(ACTConfig(), len(QPOS_NAMES), 1, size))
    meta = {"observation": {"image_height": size[0], "image_width": size[1], "state_names": list(QPOS_NAMES)}}
    return model, meta


def time_steps(agent, images, states, steps: int, warmup: int) -> np.ndarray:
    from squeezelab.agents.base import Observation

    def obs(k):
        i = k % len(images)
        s = states[i]
        return Observation(t=k / 15, width=float(s[0]), tactile=s[1:].reshape(4, 3), pressure=float("nan"),
                           image=images[i])

    for k in range(warmup):
        agent.act(obs(k))
    agent.latencies.clear()
    for k in range(steps):
        agent.act(obs(k))
    return np.asarray(agent.latencies) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", action="append", default=[])
    ap.add_argument("--sizes", default="340x480,72x96", help="random-weight mode: camera sizes")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runtimes", default="torch,openvino")
    ap.add_argument("--precisions", default="fp32,bf16,int8")
    ap.add_argument("--check-frames", type=int, default=48)
    args = ap.parse_args()
    import torch

    from squeezelab.agents.act import ov_runtime
    from squeezelab.agents.act.runtime import cpu_native_bf16

    native = cpu_native_bf16()
    ov = f"OpenVINO {__import__('openvino').__version__.split('-')[0]}" if ov_runtime.available() else "no OpenVINO"
    print(f"torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()}), {ov}, native bf16: {native}, "
          f"threads {args.threads}, load average {_load()} (cores {os.cpu_count()})", flush=True)
    sources = [(c, None) for c in args.checkpoint] or [
        (random_source(tuple(int(v) for v in s.split("x"))), s) for s in args.sizes.split(",")]
    verdicts = []
    for source, _label in sources:
        ref = make(args, source, "torch", "fp32")
        size = ref.camera_hw
        images, states, what = frames_for(ref, args.check_frames)
        ref_chunks = [ref.predict_chunk(im, s) for im, s in zip(images, states)]
        std = ref.model.action_std.detach().abs().clamp(min=1e-12).numpy()
        name = source if isinstance(source, str) else "random weights"
        print(f"\n{size[0]}x{size[1]} ({name}; model input {ref.spec.image_size[0]}x{ref.spec.image_size[1]}; "
              f"{len(images)} {what})", flush=True)
        del ref
        for runtime in args.runtimes.split(","):
            if runtime == "openvino" and not ov_runtime.available():
                print(f"  openvino: {ov_runtime.HINT}")
                continue
            for prec in args.precisions.split(","):
                if runtime == "torch" and prec == "int8":
                    continue
                if prec == "bf16" and not native:
                    print(f"  {runtime} bf16: skipped (no native bf16 on this CPU: emulated, slower than fp32)")
                    continue
                t0 = time.perf_counter()
                try:
                    agent = make(args, source, runtime, prec)
                except Exception as e:  # noqa: BLE001 - one row per failure
                    print(f"  {runtime} {prec}: could not start ({type(e).__name__}: {str(e)[:160]})")
                    continue
                t_start = time.perf_counter() - t0
                got = agent.precision
                err = max(float((np.abs(agent.predict_chunk(im, s) - r) / std).max())
                          for im, s, r in zip(images, states, ref_chunks))
                before = _load()
                ms = time_steps(agent, images, states, args.steps, args.warmup)
                p50, p99 = float(np.percentile(ms, 50)), float(np.percentile(ms, 99))
                ok = err <= TOL_STD
                note = f" -> ran {got} ({agent.runtime_note})" if got != prec else ""
                print(f"  {runtime:>8} {prec:>4}: p50 {p50:6.1f} ms  p99 {p99:6.1f} ms  max {ms.max():6.1f} ms  "
                      f"(n={len(ms)})  max|Δ| vs torch fp32 {err:.4f} action std "
                      f"[{'ok' if ok else 'FAIL'} <= {TOL_STD}]  start {t_start:.1f} s  load {before}->{_load()}"
                      f"{note}", flush=True)
                verdicts.append((size, runtime, got, p50, p99, err))
                del agent
    print("\ntargets (2 threads):")
    for size, t in TARGETS.items():
        rows = [v for v in verdicts if v[0] == size]
        if not rows:
            continue
        best = min(rows, key=lambda v: v[3])
        parts = [f"p50 {best[3]:.1f} ms (target <= {t['p50']:g}: {'met' if best[3] <= t['p50'] else 'MISSED'})"]
        if "p99" in t:
            parts.append(f"p99 {best[4]:.1f} ms (target <= {t['p99']:g}: {'met' if best[4] <= t['p99'] else 'MISSED'})")
        print(f"  {size[0]}x{size[1]} fastest = {best[1]} {best[2]}: " + ", ".join(parts))
    bad = [v for v in verdicts if v[5] > TOL_STD]
    print(f"  accuracy: {'every precision within' if not bad else f'{len(bad)} row(s) outside'} "
          f"{TOL_STD} action std of torch fp32" + ("" if sources and isinstance(sources[0][0], str)
                                                   else " (random weights: not meaningful)"))
    print(f"load average after: {_load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
