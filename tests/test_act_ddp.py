"""Distributed training: ``torchrun`` with 2 CPU processes (gloo) keeps the ranks' weights identical."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
dist = pytest.importorskip("torch.distributed")


ROOT = Path(__file__).resolve().parents[1]

HELPER = """
import json, os, sys
from pathlib import Path
from squeezelab.agents.act.checkpoint import weights_id
from squeezelab.training.act import TrainOptions, train
from squeezelab.config import ACTConfig

data, out = Path(sys.argv[1]), Path(sys.argv[2])
cfg = ACTConfig.tiny(steps=2, val_every=100, save_every=100, dropout=0.0, precision="fp32", batch_size=3)
r = train(TrainOptions(datasets=[data], out=out, cfg=cfg, quiet=True))
rank = int(os.environ["RANK"])
(out / f"rank{rank}.json").write_text(json.dumps({
    "id": weights_id(r.model.state_dict()), "step": r.step, "world": int(os.environ["WORLD_SIZE"]),
    "loss": r.last_loss}))
"""


@pytest.mark.slow
@pytest.mark.timeout(90)          # 22 s loaded
@pytest.mark.skipif(not dist.is_available() or not dist.is_gloo_available(), reason="no gloo backend")
def test_two_cpu_ranks_hold_the_same_weights(act_data, tmp_path):
    helper = tmp_path / "ddp_helper.py"
    helper.write_text(HELPER)
    out = tmp_path / "ck"
    out.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                        str(helper), str(act_data), str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=280)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    ranks = [json.loads((out / f"rank{i}.json").read_text()) for i in range(2)]
    assert all(x["world"] == 2 and x["step"] == 2 for x in ranks)
    # each rank trained on its own shard with its own dropout/latent noise: only the
    # all-reduced gradients keep the weights equal
    assert ranks[0]["id"] == ranks[1]["id"]
    from squeezelab.agents.act.checkpoint import load_checkpoint

    last = load_checkpoint(out / "last.pt")                 # written by rank 0 only
    assert last.meta["world_size"] == 2 and last.checkpoint_id == ranks[0]["id"]
    assert sorted(p.name for p in out.iterdir() if p.suffix == ".pt") == ["best.pt", "last.pt"]
