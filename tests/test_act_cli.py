"""``squeezelab train`` and ``squeezelab eval`` end to end, their errors, and life without torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from squeezelab.cli import main  # noqa: E402
from squeezelab.episodes import list_episodes, read_episode  # noqa: E402
from fakes.act import CAMERA, tiny_toml  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.timeout(320)         # 105 s loaded
def test_train_then_eval_writes_valid_trials(act_data, tmp_path, capsys):
    cfg = tiny_toml(tmp_path / "tiny.toml", val_every=2, save_every=2)
    ck = tmp_path / "ckpt"
    assert main(["train", str(act_data), "--out", str(ck), "--steps", "3", "--config", str(cfg), "-q"]) == 0
    assert (ck / "best.pt").is_file() and (ck / "last.pt").is_file()
    from squeezelab.agents.act.checkpoint import load_checkpoint

    meta = load_checkpoint(ck).meta
    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(ck), "--trials", "2", "--out", str(out), "--config", str(cfg),
                 "-q"]) == 0
    files = list_episodes(out)
    assert len(files) == 2
    for f in files:
        ep = read_episode(f, images=True)
        assert ep.agent == "act"
        assert ep.attrs["checkpoint_id"] == meta["checkpoint_id"]
        assert ep.attrs["checkpoint_path"] == str((ck / "best.pt").resolve())
        assert ep.attrs["trained_on"] == "pi"
        assert ep.images is not None and ep.images.shape[1:3] == CAMERA
        reg = ep.time >= 0
        assert reg.sum() > 10 and ep.qpos is not None
    text = capsys.readouterr().out
    assert "policy step: p50" in text


@pytest.mark.slow
@pytest.mark.timeout(180)         # 55 s loaded
def test_eval_a_checkpoint_file_with_ensembling(act_ckpt, tmp_path):
    cfg = tiny_toml(tmp_path / "tiny.toml")
    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(act_ckpt / "last.pt"), "--trials", "1", "--out", str(out),
                 "--config", str(cfg), "--temporal-ensemble", "0.01", "-q"]) == 0
    ep = read_episode(list_episodes(out)[0])
    assert ep.attrs["checkpoint_path"].endswith("last.pt")
    assert float(ep.attrs["temporal_ensemble_coeff"]) == pytest.approx(0.01)


@pytest.mark.slow
@pytest.mark.timeout(120)         # 19 s: run first, it trains act_ckpt and compiles its graph
def test_mismatched_checkpoint_is_refused_exit_2(act_ckpt, tmp_path, capsys):
    cfg = tiny_toml(tmp_path / "big.toml", camera=(48, 64))
    code = main(["eval", "--checkpoint", str(act_ckpt), "--trials", "1", "--out", str(tmp_path / "e"),
                 "--config", str(cfg), "-q"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert "trained on 24x32 images" in err and "48x64" in err
    assert len(err.splitlines()) == 1
    assert not (tmp_path / "e").exists() or not list_episodes(tmp_path / "e")   # nothing was run


def test_bad_checkpoint_and_data_errors(tmp_path, capsys):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"nope")
    assert main(["eval", "--checkpoint", str(junk), "--trials", "1", "--out", str(tmp_path / "e"), "-q"]) == 2
    assert "not a squeezelab ACT checkpoint" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", str(empty), "--out", str(tmp_path / "ck"), "--steps", "1", "-q"]) == 1
    err = capsys.readouterr().err
    assert "no trial files" in err and len(err.strip().splitlines()) == 1
    assert main(["train", str(empty), "--out", str(tmp_path / "ck"), "--resume", "--seed", "3"]) == 2
    assert "cannot change" in capsys.readouterr().err
    assert main(["train", str(empty), "--out", str(tmp_path / "ck"), "--image-size", "big"]) == 2
    assert main(["collect", "--agent", "act", "--trials", "1", "--out", str(tmp_path / "c"), "-q"]) == 2
    assert "needs a trained checkpoint" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.timeout(60)          # 13 s loaded
def test_image_size_flag_resizes(act_data, tmp_path):
    cfg = tiny_toml(tmp_path / "tiny.toml")
    ck = tmp_path / "ck"
    assert main(["train", str(act_data), "--out", str(ck), "--steps", "1", "--config", str(cfg),
                 "--image-size", "16x24", "-q"]) == 0
    from squeezelab.agents.act.policy import ACTAgent

    agent = ACTAgent.from_checkpoint(ck)
    assert agent.spec.image_size == (16, 24) and agent.camera_hw == CAMERA
    import numpy as np

    chunk = agent.predict_chunk(np.zeros((*CAMERA, 3), np.uint8), np.zeros(13, np.float32))
    assert chunk.shape == (10, 1)


NO_TORCH = """
import sys
sys.modules['torch'] = None          # import torch -> ModuleNotFoundError
import squeezelab.agents.act as act  # the package itself imports without torch
try:
    act.ACTAgent
except ModuleNotFoundError as e:
    print('HINT', e)
from squeezelab.cli import main
print('CODE', main(sys.argv[1:]))
"""


def test_without_torch_a_one_line_hint(act_data, tmp_path):
    r = subprocess.run([sys.executable, "-c", NO_TORCH, "train", str(act_data), "--out", str(tmp_path / "ck")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "HINT the ACT policy needs PyTorch: pip install 'squeezelab[act]'" in r.stdout, r.stdout + r.stderr
    assert "CODE 1" in r.stdout
    assert "pip install 'squeezelab[act]'" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-c", NO_TORCH, "--help"], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert "train" in r.stdout and "eval" in r.stdout
