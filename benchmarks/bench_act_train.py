"""ACT training throughput (samples/s) and peak memory on this machine.

    .venv/bin/python benchmarks/bench_act_train.py [DATASET_DIR] [--batch-sizes 8,16] [--steps 12]

Times full optimiser steps (batch assembly, forward, masked L1 + KL loss,
backward, gradient clipping, fused AdamW) of the default-size ACT at the
simulator's default 72x96 images, after two warm-up steps, for each batch
size; prints samples/s, seconds per step, and what the default schedule
(``agents.act.steps`` x ``batch_size``) would take.  With a dataset folder
it trains on real trials (and times the image cache against per-sample
HDF5 reads); without one it uses random images.  Peak memory is the
process's maximum resident set (``resource.getrusage``).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", nargs="?", default=None)
    ap.add_argument("--batch-sizes", default="8")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--image-size", default="72x96")
    ap.add_argument("--precision", default="auto")
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    import torch

    from squeezelab.agents.act.model import ACT, ModelSpec, act_loss
    from squeezelab.agents.act.runtime import autocast, resolve_precision
    from squeezelab.training.act import clip_gradients, make_optimizer
    from squeezelab.config import ACTConfig

    if args.threads:
        torch.set_num_threads(args.threads)
    hw = tuple(int(v) for v in args.image_size.split("x"))
    cfg = ACTConfig()
    device = torch.device("cpu")
    precision = resolve_precision(args.precision, device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {precision}, image {hw[0]}x{hw[1]}, "
          f"load average {os.getloadavg()[0]:.2f} (cores {os.cpu_count()})")

    source = None
    if args.dataset:
        from squeezelab.training.data import ChunkDataset, compute_stats, scan

        trials, _ = scan([args.dataset])
        t0 = time.perf_counter()
        source = ChunkDataset(trials, cfg.chunk_size, hw)
        t_cache = time.perf_counter() - t0
        frames = len(source)
        rng = np.random.default_rng(0)
        idx = rng.integers(0, len(source), 256)
        t0 = time.perf_counter()
        for i in range(0, 256, 8):
            source.batch(idx[i:i + 8])
        t_cached = (time.perf_counter() - t0) / 32
        for t in trials:
            t.images = None
        lazy = ChunkDataset(trials, cfg.chunk_size, hw, cache_mb=0)
        t0 = time.perf_counter()
        for i in range(0, 256, 8):
            lazy.batch(idx[i:i + 8])
        t_lazy = (time.perf_counter() - t0) / 32
        lazy.close()
        source = ChunkDataset(trials, cfg.chunk_size, hw)
        stats = compute_stats(trials, cfg.std_floor)
        print(f"data: {len(trials)} trials, {frames} frames; caching all images took {t_cache:.2f} s "
              f"({t_cache / frames * 1e3:.2f} ms/frame); a batch of 8: cached {t_cached * 1e3:.2f} ms, "
              f"per-sample HDF5 reads {t_lazy * 1e3:.2f} ms")

    for bs in [int(b) for b in args.batch_sizes.split(",")]:
        torch.manual_seed(0)
        model = ACT(ModelSpec.from_config(cfg, 13, 1, hw))
        if source is not None:
            model.set_stats(stats)
        model.backbone.to(memory_format=torch.channels_last)
        model.train()
        opt = make_optimizer(model, cfg)
        rng = np.random.default_rng(1)

        def batch() -> dict:
            if source is not None:
                b = source.batch(rng.integers(0, len(source), bs))
            else:
                b = {"images": rng.integers(0, 256, (bs, *hw, 3), dtype=np.uint8),
                     "state": rng.normal(size=(bs, 13)).astype(np.float32),
                     "actions": rng.normal(size=(bs, cfg.chunk_size, 1)).astype(np.float32),
                     "is_pad": np.zeros((bs, cfg.chunk_size), bool)}
            return {k: torch.from_numpy(v) for k, v in b.items()}

        def step() -> float:
            b = batch()
            with autocast(device, precision):
                out = model(b["images"], b["state"], b["actions"], b["is_pad"])
            loss = act_loss(out, model.normalise_actions(b["actions"]), b["is_pad"], cfg.kl_weight)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            clip_gradients(list(model.parameters()), cfg.grad_clip_norm)    # as squeezelab train does
            opt.step()
            return float(loss.detach())

        for _ in range(2):
            step()
        times = []
        for _ in range(args.steps):
            t0 = time.perf_counter()
            step()
            times.append(time.perf_counter() - t0)
        per_step = float(np.median(times))
        sps = bs / per_step
        total = cfg.steps * per_step
        print(f"batch {bs:3d}: {per_step:.3f} s/step (median of {args.steps}; mean {np.mean(times):.3f}), "
              f"{sps:.1f} samples/s; default {cfg.steps} steps x batch {bs} -> {total / 60:.1f} min", flush=True)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024   # KiB on Linux
    print(f"peak memory (max RSS): {peak_mb:.0f} MiB; load average after {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
