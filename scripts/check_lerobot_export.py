#!/usr/bin/env python
"""Load a squeezelab LeRobot export with lerobot itself and read frames, video decoded.

Runs in the lerobot environment (benchmarks/setup_lerobot_env.sh makes .venv-lerobot/),
offline:

    HF_HUB_OFFLINE=1 .venv-lerobot/bin/python scripts/check_lerobot_export.py OUT [--repo-id ID]

Prints what LeRobotDataset sees (episodes, frames, fps, features, camera keys, the
episode metadata squeezelab adds) and checks a few frames from every episode against
the parquet data: state, action, episode and frame indices, a decoded wrist image
of the right shape and range that matches the recorded frame in the source HDF5,
delta-timestamp action chunks as ACT asks for them, and a forward pass of a small
LeRobot ACT policy on them (inputs normalised from meta/stats.json by its preprocessor).
Exit status 0 when every check passes.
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
    ap.add_argument("root", type=Path, help="the export folder (squeezelab export --format lerobot --out ROOT)")
    ap.add_argument("--repo-id", default=None, help="repo id to open it under (default: from meta/squeezelab.json)")
    ap.add_argument("--frames", type=int, default=3, help="frames checked per episode")
    args = ap.parse_args()

    import h5py
    import numpy as np
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    import importlib.metadata as md

    root = args.root.resolve()
    sq = json.loads((root / "meta" / "squeezelab.json").read_text())
    repo_id = args.repo_id or sq.get("repo_id", "squeezelab/squeeze")
    print(f"lerobot {md.version('lerobot')} torch {torch.__version__} HF_HUB_OFFLINE={os.environ['HF_HUB_OFFLINE']}")
    t0 = time.perf_counter()
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    ds = LeRobotDataset(repo_id, root=root)
    print(f"loaded {repo_id} from {root} in {time.perf_counter() - t0:.2f} s")
    print(ds)
    print(f"episodes {ds.num_episodes}  frames {ds.num_frames}  fps {ds.fps}  video backend {ds.video_backend}")
    print(f"camera keys {meta.camera_keys}  video keys {meta.video_keys}")
    for k, ft in meta.features.items():
        print(f"  {k:28s} {ft['dtype']:8s} {tuple(ft['shape'])}")
    print(f"tasks: {list(meta.tasks.index)}")
    failures = []

    def check(ok: bool, what: str) -> None:
        if not ok:
            failures.append(what)
            print(f"  FAIL {what}")

    check(ds.num_frames == meta.info["total_frames"] == len(ds), "frame count")
    eps = meta.episodes
    extra = [c for c in ("agent", "bottle", "trial", "sigma_pa", "complete", "source_file") if c in eps.column_names]
    print(f"episode metadata columns: {len(eps.column_names)} (squeezelab: {extra})")
    check(len(extra) == 6, "squeezelab episode metadata")
    for e in range(ds.num_episodes):
        row = eps[e]
        print(f"  episode {e}: {row['length']} frames, agent {row['agent']}, bottle {row['bottle']}, "
              f"trial {row['trial']}, sigma {row['sigma_pa']:.1f} Pa, source {Path(row['source_file']).name}")
    vid = meta.video_keys[0] if meta.video_keys else None
    t0 = time.perf_counter()
    n_read = 0
    diffs: list[float] = []
    for e in range(ds.num_episodes):
        a, b = eps[e]["dataset_from_index"], eps[e]["dataset_to_index"]
        for idx in sorted({a, (a + b) // 2, b - 1} if args.frames >= 3 else {a}):
            item = ds[idx]
            n_read += 1
            check(int(item["episode_index"]) == e, f"episode_index at {idx}")
            check(int(item["frame_index"]) == idx - a, f"frame_index at {idx}")
            check(tuple(item["observation.state"].shape) == (13,), f"state shape at {idx}")
            check(item["task"] == meta.tasks.index[0], f"task at {idx}")
            if vid is not None:
                img = item[vid]
                h, w, c = meta.features[vid]["shape"]
                check(tuple(img.shape) == (c, h, w), f"{vid} shape {tuple(img.shape)} at {idx}")
                check(img.dtype == torch.float32 and 0.0 <= float(img.min()) and float(img.max()) <= 1.0,
                      f"{vid} range at {idx}")
                check(float(img.std()) > 0.0, f"{vid} is blank at {idx}")
                # the decoded frame is the recorded one (not a neighbour): compare with the source file
                k = idx - a
                with h5py.File(eps[e]["source_file"], "r") as f:
                    src = f["observations/images/wrist"]
                    near = {j: np.abs(img.permute(1, 2, 0).numpy() - src[j] / 255.0).mean()
                            for j in (k - 1, k, k + 1) if 0 <= j < len(src)}
                diffs.append(near[k])
                check(near[k] < 0.06, f"{vid} at {idx} differs from the recorded frame by {near[k]:.3f}")
                # (neighbouring frames of a real trial can differ by less than the codec's error: allow that)
                check(near[k] <= min(near.values()) + 0.005, f"{vid} at {idx} is closer to a neighbouring frame")
    dt = time.perf_counter() - t0
    item = ds[eps[0]["dataset_from_index"]]
    print(f"read {n_read} frames with video decoded in {dt:.2f} s ({1e3 * dt / max(n_read, 1):.1f} ms/frame)")
    if diffs:
        print(f"decoded vs recorded frames: mean |difference| {np.mean(diffs):.4f}, max {np.max(diffs):.4f} "
              "(0..1 scale)")
    print("first frame:", {k: (tuple(v.shape), str(v.dtype)) if hasattr(v, "shape") else v for k, v in item.items()})
    if vid is not None:
        img = item[vid]
        print(f"  {vid}: mean per channel {[round(float(x), 3) for x in img.mean(dim=(1, 2))]}")

    # ACT's way of asking: the next 10 actions and the current image, by delta timestamps
    fps = ds.fps
    delta = {"action": [i / fps for i in range(10)]}
    if vid is not None:
        delta[vid] = [0.0]
    ds2 = LeRobotDataset(repo_id, root=root, delta_timestamps=delta)
    last = eps[0]["dataset_to_index"] - 3
    chunk = ds2[last]
    print(f"delta_timestamps item at {last}: action {tuple(chunk['action'].shape)}, "
          f"action_is_pad {chunk['action_is_pad'].int().tolist()}")
    adim = tuple(meta.features["action"]["shape"])
    want = (10,) if adim == (1,) else (10, *adim)          # LeRobot loads a shape-(1,) feature as a scalar
    check(tuple(chunk["action"].shape) == want and int(chunk["action_is_pad"].sum()) == 7, "action chunk padding")

    loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, num_workers=0)
    batch = next(iter(loader))
    print("batch:", {k: tuple(v.shape) for k, v in batch.items() if hasattr(v, "shape")})

    # LeRobot's ACT (small, random weights) takes a batch of action chunks: the features are
    # what its policies expect (the privileged.* / squeezelab.* extras are not policy inputs)
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    feats = dataset_to_policy_features(meta.features)
    print("policy features:", {k: (v.type.name, tuple(v.shape)) for k, v in feats.items()})
    check(set(feats) == {"observation.state", "action"} | set(meta.video_keys), "policy features")
    outputs = {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}
    inputs = {k: f for k, f in feats.items() if k not in outputs}
    if vid is not None:
        cfg = ACTConfig(input_features=inputs, output_features=outputs, chunk_size=10, n_action_steps=10,
                        dim_model=64, dim_feedforward=128, n_encoder_layers=1, n_vae_encoder_layers=1,
                        pretrained_backbone_weights=None, device="cpu")
        torch.manual_seed(0)
        policy = ACTPolicy(cfg)
        chunks = next(iter(torch.utils.data.DataLoader(ds2, batch_size=4, shuffle=True)))
        from lerobot.policies.factory import make_pre_post_processors

        pre, _post = make_pre_post_processors(cfg, dataset_stats=meta.stats)   # normalises with meta/stats.json
        chunks = pre(chunks)
        try:
            loss, parts = policy.forward(chunks)
        except RuntimeError as e:
            if adim != (1,):
                raise
            # LeRobot gives a shape-(1,) feature as a scalar per frame: its ACT cannot take a 1-d action
            print(f"note: LeRobot's ACT fails on this 1-d action ({str(e).splitlines()[0]}); "
                  "squeezelab export's default --action move+width is what it trains on")
        else:
            print(f"LeRobot ACT forward (inputs normalised with meta/stats.json by its preprocessor) on a batch "
                  f"of {tuple(chunks['action'].shape)} action chunks: "
                  f"loss {loss.item():.3f} {parts}")
            check(bool(torch.isfinite(loss.detach())), "ACT loss is finite")
    if failures:
        print(f"{len(failures)} check(s) FAILED")
        return 1
    print("OK: lerobot loads the export and decodes its frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
