"""Training: data selection, split, statistics, sampler, resume, Ctrl-C, pretrained backbone."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from squeezelab.agents.act.checkpoint import load_checkpoint  # noqa: E402
from squeezelab.training.data import (  # noqa: E402
    ChunkDataset, DatasetError, ShardedSampler, compute_stats, regulation_slice, scan, split,
)
from squeezelab.training.act import TrainError  # noqa: E402
from squeezelab.episodes import list_episodes, read_episode  # noqa: E402
from fakes.act import CAMERA, collect, tiny_toml, train_tiny  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_scan_reads_regulation_steps_of_complete_trials(act_data):
    trials, infos = scan([act_data])
    assert len(trials) == 3 and infos[0].used == 3
    for t in trials:
        ep = read_episode(t.path)
        reg = ep.time >= 0
        np.testing.assert_array_equal(t.state, ep.qpos[reg])
        np.testing.assert_array_equal(t.actions, ep.action[reg])
        assert t.agent == "pi" and t.image_hw == CAMERA


def test_regulation_slice():
    t = np.array([-0.2, -0.1, 0.0, 0.1, 0.2])
    assert regulation_slice(t, None) == slice(2, 5)
    assert regulation_slice(np.array([-1.0]), None) is None
    from squeezelab.episodes import EpisodeError

    with pytest.raises(EpisodeError):
        regulation_slice(np.array([0.0, -0.1, 0.1]), None)


def test_incomplete_trials_are_skipped(act_data, tmp_path):
    import shutil

    d = tmp_path / "mixed"
    shutil.copytree(act_data, d)
    first = list_episodes(d)[0]
    with h5py.File(first, "r+") as f:
        f.attrs["complete"] = False
    trials, infos = scan([d])
    assert len(trials) == 2 and infos[0].skipped == {"incomplete": 1}
    for p in list_episodes(d):
        with h5py.File(p, "r+") as f:
            f.attrs["complete"] = False
    with pytest.raises(DatasetError, match=r"no complete trials with images .*\(3 incomplete\)"):
        scan([d])


def test_empty_and_missing_folders(tmp_path):
    with pytest.raises(DatasetError, match="no trial files"):
        scan([tmp_path])
    with pytest.raises(DatasetError, match="no such dataset folder"):
        scan([tmp_path / "nope"])


def test_split_is_by_trial_and_deterministic(act_data):
    trials, _ = scan([act_data])
    a_train, a_val = split(trials, 0.34, seed=3)
    b_train, b_val = split(trials, 0.34, seed=3)
    assert [t.path for t in a_val] == [t.path for t in b_val] and len(a_val) == 1
    assert {t.path for t in a_train} | {t.path for t in a_val} == {t.path for t in trials}
    assert not {t.path for t in a_train} & {t.path for t in a_val}
    vals = {split(trials, 0.34, seed=s)[1][0].path for s in range(12)}
    assert len(vals) > 1                                     # the seed matters
    assert split(trials[:1], 0.5, 0) == (trials[:1], [])


def test_stats_over_trials_of_different_lengths(act_data):
    trials, _ = scan([act_data])
    assert len({t.steps for t in trials}) > 1                # no equal-length stacking needed
    s = compute_stats(trials, std_floor=1e-2)
    allstate = np.concatenate([t.state for t in trials])
    np.testing.assert_allclose(s["state_mean"], allstate.mean(0), rtol=1e-5, atol=1e-6)
    assert min(s["state_std"]) >= 1e-2
    assert s["steps"] == sum(t.steps for t in trials)


def test_chunks_pad_past_the_end(act_data):
    trials, _ = scan([act_data])
    ds = ChunkDataset(trials, 10, CAMERA)
    last = int(ds.offsets[1]) - 1                            # the last step of the first trial
    b = ds.batch([0, last - 3, last])
    t = trials[0]
    np.testing.assert_array_equal(b["actions"][0, :, 0], t.actions[:10, 0])
    assert b["is_pad"][1].tolist() == [False] * 4 + [True] * 6
    assert b["is_pad"][2].tolist() == [False] + [True] * 9
    assert (b["actions"][2, 1:] == 0).all()
    lazy = ChunkDataset(trials, 10, CAMERA, cache_mb=0)     # per-sample reads give the same batch
    assert not lazy.cached
    for t2 in trials:
        t2.images = None
    lazy = ChunkDataset(trials, 10, CAMERA, cache_mb=0)
    b2 = lazy.batch([0, last - 3, last])
    for k in b:
        np.testing.assert_array_equal(b[k], b2[k])
    lazy.close()


def test_sampler_shards_and_resumes():
    r0 = ShardedSampler(50, 4, seed=1, rank=0, world=2)
    r1 = ShardedSampler(50, 4, seed=1, rank=1, world=2)
    e0 = np.concatenate([r0.next_batch() for _ in range(7)])[:25]
    e1 = np.concatenate([r1.next_batch() for _ in range(7)])[:25]
    assert not set(e0) & set(e1) and len(set(e0) | set(e1)) == 50
    s = ShardedSampler(37, 5, seed=2)
    for _ in range(9):
        s.next_batch()
    state = s.state()
    expected = [s.next_batch() for _ in range(5)]
    t = ShardedSampler(37, 5, seed=2)
    t.load_state(state)
    for e in expected:
        np.testing.assert_array_equal(t.next_batch(), e)


def _weights(path: Path) -> dict:
    return load_checkpoint(path).weights


@pytest.mark.slow
@pytest.mark.timeout(60)          # 12 s loaded
def test_resume_continues_exactly(act_data, tmp_path):
    straight = tmp_path / "straight"
    train_tiny(act_data, straight, steps=6, val_every=3, save_every=3, dropout=0.1)
    split_run = tmp_path / "split"
    train_tiny(act_data, split_run, steps=3, val_every=3, save_every=3, dropout=0.1)
    r = train_tiny(act_data, split_run, steps=6, resume=True)
    assert r.step == 6
    a, b = _weights(straight / "last.pt"), _weights(split_run / "last.pt")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    assert load_checkpoint(split_run / "last.pt").meta["step"] == 6


@pytest.mark.slow
@pytest.mark.timeout(90)          # 22 s loaded
def test_a_budget_snapshot_is_the_shorter_run(act_data, tmp_path):
    """The checkpoint kept at step k of a longer run is the best.pt of a k-step run (no lr schedule)."""
    from squeezelab.training.act import snapshot_dir

    long_run = tmp_path / "long"
    train_tiny(act_data, long_run, steps=6, val_every=1, save_every=6, dropout=0.1, snapshots=(2, 3))
    short = tmp_path / "short"
    train_tiny(act_data, short, steps=3, val_every=1, save_every=6, dropout=0.1)
    a, b = _weights(snapshot_dir(long_run, 3) / "best.pt"), _weights(short / "best.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    assert (snapshot_dir(long_run, 2) / "best.pt").is_file()
    assert load_checkpoint(long_run / "last.pt").meta["step"] == 6
    # Resuming past a budget it never kept is refused; one it ends on is kept on resume.
    with pytest.raises(TrainError, match=r"budget\(s\) \[1\].*fresh --out"):
        train_tiny(act_data, long_run, steps=8, resume=True, snapshots=(1, 8))
    train_tiny(act_data, short, steps=5, resume=True, snapshots=(3, 5))
    c = _weights(snapshot_dir(short, 3) / "best.pt")
    for k in b:
        torch.testing.assert_close(c[k], b[k], rtol=0, atol=0, msg=k)
    assert (snapshot_dir(short, 5) / "best.pt").is_file()
    with pytest.raises(TrainError, match="outside"):
        train_tiny(act_data, tmp_path / "x", steps=3, snapshots=(4,))
    with pytest.raises(TrainError, match="multiples of val_every"):
        train_tiny(act_data, tmp_path / "y", steps=6, val_every=2, snapshots=(3,))


def test_resume_needs_last_pt_and_the_same_data(act_data, act_ckpt, tmp_path):
    with pytest.raises(TrainError, match="no last.pt"):
        train_tiny(act_data, tmp_path / "empty", steps=2, resume=True)
    with pytest.raises(TrainError, match="already holds checkpoints: --resume"):
        train_tiny(act_data, act_ckpt, steps=2)             # a fresh run never overwrites one
    other = collect(tmp_path / "other", trials=2, seed=5)
    with pytest.raises(TrainError, match="trained on datasets"):
        train_tiny(other, act_ckpt, steps=8, resume=True)


def test_pretrained_backbone_is_loaded(act_data, tmp_path):
    from test_act_resnet import torchvision_resnet18_state_dict

    sd = torchvision_resnet18_state_dict()
    f = tmp_path / "resnet18-imagenet.pth"
    torch.save(sd, f)
    out = tmp_path / "ck"
    train_tiny(act_data, out, steps=2, val_every=2, lr_backbone=0.0, pretrained_backbone=f)
    ck = load_checkpoint(out / "last.pt")
    assert ck.meta["pretrained_backbone"] == str(f.resolve())
    for k in ("conv1.weight", "layer4.1.bn2.running_var", "layer2.0.downsample.0.weight"):
        torch.testing.assert_close(ck.weights["backbone." + k], sd[k])     # lr_backbone 0: frozen
    bad = tmp_path / "bad.pth"
    torch.save({"conv1.weight": torch.zeros(1)}, bad)
    with pytest.raises(TrainError, match="--pretrained-backbone: .*not a torchvision ResNet18"):
        train_tiny(act_data, tmp_path / "ck2", steps=1, pretrained_backbone=bad)


@pytest.mark.realtime
@pytest.mark.e2e
def test_ctrl_c_saves_last_and_exits_0(act_data, tmp_path):
    cfg = tiny_toml(tmp_path / "tiny.toml", save_every=3, val_every=1000, steps=100000)
    out = tmp_path / "ck"
    proc = subprocess.Popen([sys.executable, "-m", "squeezelab", "train", str(act_data), "--out", str(out),
                             "--config", str(cfg), "-q"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "last.pt").exists():
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "training never saved last.pt"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, output
    assert "SIGINT: stopped at step" in output
    ck = load_checkpoint(out / "last.pt")
    assert 3 <= ck.meta["step"] < 100000 and ck.optimizer is not None
    assert (out / "best.pt").is_file()


def test_no_validation_with_one_trial(act_data, tmp_path):
    import shutil

    d = tmp_path / "one"
    d.mkdir()
    shutil.copy(list_episodes(act_data)[0], d)
    r = train_tiny(d, tmp_path / "ck", steps=2)
    assert r.step == 2 and not np.isfinite(r.best_val_l1)
    assert load_checkpoint(tmp_path / "ck").meta["val_trials"] == []
