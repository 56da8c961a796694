"""`squeezelab reproduce` end to end at toy size: every stage, the report, resuming."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch", reason="reproduce needs the [act] extra")

from rich.console import Console

from squeezelab.config import ACTConfig, load_config
from squeezelab.reproduce import STAGES, Study, StudyPlan

TINY_PLAN = StudyPlan(manual_people=1, pi_trials=3, pi_bottles=1, teleop_trials=3, teleop_bottles=1,
                      eval_trials=2, eval_bottles=1, train_steps=6, quick=True)


def tiny_cfg():
    cfg = load_config(None, sets=["rig.camera.height=24", "rig.camera.width=32", "protocol.s_max_g=6.0"])
    cfg.agents.act = ACTConfig.tiny(steps=6, val_every=3, save_every=3)
    return cfg


def test_the_study_runs_every_stage_writes_the_report_and_resumes(tmp_path):
    out = tmp_path / "study"
    console = Console(file=open(tmp_path / "log.txt", "w"), width=120)
    study = Study(tiny_cfg(), out, TINY_PLAN, seed=0, console=console, quiet=True)
    report = study.run()
    state = json.loads((out / "study.json").read_text())
    assert set(state["stages"]) == set(STAGES) and all(s["done"] for s in state["stages"].values())
    for folder in ("manual", "pi", "teleop", "constant", "eval_pi", "eval_teleop"):
        assert list((out / folder).glob("episode_*.hdf5")), folder
    assert (out / "ckpt_pi" / "best.pt").exists() and (out / "ckpt_teleop" / "last.pt").exists()
    text = report.read_text()
    for needle in ("| Manual |", "| PI |", "| Teleop |", "| Π_PI |", "| Π_Teleop |", "78%", "40%",
                   "figures/histograms.png", "figures/pi_trial.png", "figures/constant_trial.png", "seed"):
        assert needle in text, needle
    assert (out / "figures" / "histograms.png").stat().st_size > 1000
    # The evaluation trials say which policy ran and what it was trained on.
    import h5py
    ev = sorted((out / "eval_pi").glob("episode_*.hdf5"))[0]
    with h5py.File(ev, "r") as f:
        assert f.attrs["agent"] == "act" and f.attrs["trained_on"] == "pi"

    # Run again: every stage is kept, nothing is recomputed.
    mtime = (out / "pi" / "episode_0000.hdf5").stat().st_mtime_ns
    again = Study(tiny_cfg(), out, TINY_PLAN, seed=0, console=console, quiet=True)
    assert all(again.is_done(s) for s in STAGES)
    again.run()
    assert (out / "pi" / "episode_0000.hdf5").stat().st_mtime_ns == mtime

    # A different evaluation size redoes the evaluations and the report, not the rest.
    bigger = StudyPlan(**{**TINY_PLAN.__dict__, "eval_trials": 3})
    changed = Study(tiny_cfg(), out, bigger, seed=0, console=console, quiet=True)
    assert [s for s in STAGES if not changed.is_done(s)] == ["eval_pi", "eval_teleop", "report"]
