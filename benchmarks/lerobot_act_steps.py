#!/usr/bin/env python
"""LeRobot's own ACT training steps on a LeRobot v3.0 dataset, timed (runs in .venv-lerobot/).

    HF_HUB_OFFLINE=1 .venv-lerobot/bin/python benchmarks/lerobot_act_steps.py ROOT --steps 20 --warmup 3 \
        [--precision fp32|bf16] [--num-workers 4] [--threads 2]

Called by ``benchmarks/bench_act_vs_lerobot.py``; prints one JSON line.  Every part
is LeRobot 0.4.4's: ``LeRobotDataset`` with the action chunk as delta timestamps
(video frames decoded by its backend), ``torch.utils.data.DataLoader`` as
``lerobot_train`` builds it (shuffle, ``num_workers`` -- LeRobot's default is 4 --,
prefetch 2), ``make_policy`` / ``make_pre_post_processors`` (normalisation),
the ACT optimiser preset, and ``lerobot_train.update_policy`` itself (forward,
backward, gradient clipping, optimiser step) under an ``accelerate.Accelerator``
on the CPU -- ``mixed_precision="bf16"`` for ``--precision bf16`` (LeRobot's
default is fp32).  The ACT config is LeRobot's default (width 512, 8 heads,
feed-forward 3200, 4 + 1 layers, VAE 4 layers, latent 32) with squeezelab's chunk
of 10 and no pretrained backbone download (``pretrained_backbone_weights=None``),
so both sides train the same 51.6 M-parameter model from the same frames.

A step's time is taken as ``lerobot_train`` measures it: the wait for the next
batch plus the update; steps/s after ``--warmup`` steps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--repo-id", default="squeezelab/bench")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--num-workers", type=int, default=4)
    ap.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=10)
    args = ap.parse_args()

    import torch
    from accelerate import Accelerator

    from lerobot.configs.types import FeatureType
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    feats = dataset_to_policy_features(meta.features)
    inputs = {k: f for k, f in feats.items() if k in ("observation.state", "observation.images.wrist")}
    outputs = {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}
    cfg = ACTConfig(chunk_size=args.chunk, n_action_steps=args.chunk, device="cpu",
                    pretrained_backbone_weights=None, input_features=inputs, output_features=outputs,
                    push_to_hub=False)
    delta = resolve_delta_timestamps(cfg, meta)
    t0 = time.perf_counter()
    ds = LeRobotDataset(args.repo_id, root=args.root, delta_timestamps=delta)
    t_open = time.perf_counter() - t0
    policy = make_policy(cfg=cfg, ds_meta=ds.meta)
    pre, _post = make_pre_post_processors(policy_cfg=cfg, dataset_stats=ds.meta.stats)
    preset = cfg.get_optimizer_preset()               # lerobot_train's cfg.optimizer (the policy's preset)
    optimizer = preset.build(policy.get_optim_params())
    accelerator = Accelerator(cpu=True, mixed_precision="bf16" if args.precision == "bf16" else "no")
    loader = torch.utils.data.DataLoader(ds, num_workers=args.num_workers, batch_size=args.batch_size,
                                         shuffle=True, pin_memory=False, drop_last=False,
                                         prefetch_factor=2 if args.num_workers > 0 else None)
    policy, optimizer, loader = accelerator.prepare(policy, optimizer, loader)
    policy.train()
    meters = {"loss": AverageMeter("loss", ":.3f"), "grad_norm": AverageMeter("grdn", ":.3f"),
              "lr": AverageMeter("lr", ":0.1e"), "update_s": AverageMeter("updt_s", ":.3f"),
              "dataloading_s": AverageMeter("data_s", ":.3f")}
    tracker = MetricsTracker(args.batch_size, ds.num_frames, ds.num_episodes, meters, initial_step=0,
                             accelerator=accelerator)

    def cycle(it):
        while True:
            for b in it:
                # The one adaptation: LeRobot 0.4.4 stores a shape-(1,) feature as a scalar column (its own
                # writer does too), so a 1-d action comes back as a (B, chunk) chunk; its ACT wants
                # (B, chunk, action_dim).  A view, no copy.
                if b["action"].dim() == 2:
                    b["action"] = b["action"][..., None]
                yield b

    batches = cycle(loader)
    times, data_s, update_s = [], [], []
    n_params = sum(p.numel() for p in policy.parameters())
    for k in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        batch = pre(next(batches))
        t1 = time.perf_counter()
        tracker, _ = update_policy(tracker, policy, batch, optimizer, preset.grad_clip_norm,
                                   accelerator=accelerator)
        t2 = time.perf_counter()
        if k >= args.warmup:
            times.append(t2 - t0)
            data_s.append(t1 - t0)
            update_s.append(t2 - t1)
    import numpy as np

    per_step = float(np.mean(times))
    print(json.dumps({
        "lerobot": __import__("lerobot").__version__ if hasattr(__import__("lerobot"), "__version__") else "?",
        "torch": torch.__version__, "threads": torch.get_num_threads(), "precision": args.precision,
        "num_workers": args.num_workers, "batch_size": args.batch_size, "steps": args.steps,
        "frames": ds.num_frames, "episodes": ds.num_episodes, "parameters": n_params,
        "image": list(ds[0]["observation.images.wrist"].shape), "open_s": round(t_open, 2),
        "s_per_step": per_step, "median_s_per_step": float(np.median(times)),
        "data_s": float(np.mean(data_s)), "update_s": float(np.mean(update_s)),
        "samples_per_s": args.batch_size / per_step,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
