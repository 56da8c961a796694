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


@pytest.mark.slow
@pytest.mark.timeout(300)         # 35 s loaded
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


@pytest.mark.slow
@pytest.mark.timeout(900)          # two whole toy studies and a third budget: ~3 min on 2 idle cores
def test_seeds_and_a_budget_curve(tmp_path):
    """Two seeds, each a whole study with a budget curve; the report over them; adding a budget
    continues the trainings and evaluates only the new budget."""
    from squeezelab.reproduce import SeedStudies
    from squeezelab.training.act import snapshot_dir

    out = tmp_path / "seeds"
    console = Console(file=open(tmp_path / "log.txt", "w"), width=120)
    plan = StudyPlan(**{**TINY_PLAN.__dict__, "budgets": (3, 6)})
    cfg = tiny_cfg()
    cfg.agents.act.runtime = "torch"          # no OpenVINO conversion per evaluation: 12 of them here
    runner = SeedStudies(cfg, out, plan, [0, 1], console, quiet=True)
    report = runner.run().read_text()
    for s in (0, 1):
        st = out / f"seed-{s}"
        assert (st / "report.md").exists()
        assert (snapshot_dir(st / "ckpt_pi", 3) / "best.pt").exists()
        assert list((st / "eval_teleop-b3").glob("episode_*.hdf5"))
    # different seeds drew different demonstrations
    import h5py
    with h5py.File(out / "seed-0" / "pi" / "episode_0000.hdf5") as a, \
            h5py.File(out / "seed-1" / "pi" / "episode_0000.hdf5") as b:
        assert a.attrs["p_init"] != b.attrs["p_init"]
    assert "| 0 |" in report and "| 1 |" in report
    assert "two-level bootstrap" in report and "## Training-budget curve" in report
    batch = cfg.agents.act.batch_size
    assert f"| 3 | {3 * batch} |" in report and f"| 6 | {6 * batch} |" in report   # steps, samples seen
    # the step of the checkpoint each budget kept, per seed and policy (the best validation so far)
    from squeezelab.agents.act.checkpoint import load_checkpoint
    kept = [[load_checkpoint(snapshot_dir(out / f"seed-{s}" / f"ckpt_{p}", 6)).meta["step"] for s in (0, 1)]
            for p in ("pi", "teleop")]
    assert all(1 <= k <= 6 for ks in kept for k in ks)
    assert f"| 6 | {6 * batch} | {kept[0][0]}, {kept[0][1]} / {kept[1][0]}, {kept[1][1]} |" in report
    # a budget on the way has the validation L1 of the checkpoint it kept (the ablation's reference row)
    from squeezelab.reproduce_report import _val_l1
    l1 = load_checkpoint(snapshot_dir(out / "seed-0" / "ckpt_pi", 3)).meta["best_val_l1"]
    assert _val_l1(runner.studies[0], "train_pi", 3) == f"{l1:.3f}"
    assert _val_l1(runner.studies[0], "train_pi", 4) == "—"          # not a budget of this study
    assert (out / "figures" / "budget_curve.png").stat().st_size > 1000

    # a third budget: the trainings continue to 9 steps; only the new budget's evaluations run
    more = StudyPlan(**{**plan.__dict__, "budgets": (3, 6, 9)})
    again = SeedStudies(cfg, out, more, [0], console, quiet=True)
    todo = [s for s in again.studies[0].stages if not again.studies[0].is_done(s)]
    assert todo == ["train_pi", "train_teleop", "eval_pi-b9", "eval_teleop-b9", "report"]
    mtime = next((out / "seed-0" / "eval_pi-b3").glob("episode_*.hdf5")).stat().st_mtime_ns
    again.run()
    assert next((out / "seed-0" / "eval_pi-b3").glob("episode_*.hdf5")).stat().st_mtime_ns == mtime
    assert (snapshot_dir(out / "seed-0" / "ckpt_teleop", 9) / "best.pt").exists()

    # A budget that kept the same weights as a budget already evaluated reuses its trials: make the
    # 9-step budget keep the 3-step checkpoint (as when validation stops improving) and evaluate again.
    import shutil
    st0 = again.studies[0]
    b9 = snapshot_dir(out / "seed-0" / "ckpt_pi", 9) / "best.pt"
    b9.unlink()
    shutil.copy2(snapshot_dir(out / "seed-0" / "ckpt_pi", 3) / "best.pt", b9)
    st0.records["eval_pi-b9"].done = False
    st0.run(only=["eval_pi-b9"])
    rec = json.loads((out / "seed-0" / "study.json").read_text())["stages"]
    assert rec["eval_pi-b9"]["summary"]["reused_from"] == "eval_pi-b3"
    assert rec["eval_pi-b9"]["summary"]["budget_steps"] == 9
    assert rec["eval_pi-b9"]["summary"]["sigma_mean"] == rec["eval_pi-b3"]["summary"]["sigma_mean"]
    src = sorted(p.name for p in (out / "seed-0" / "eval_pi-b3").glob("episode_*.hdf5"))
    assert sorted(p.name for p in (out / "seed-0" / "eval_pi-b9").glob("episode_*.hdf5")) == src
    assert (json.loads((out / "seed-0" / "eval_pi-b9" / "manifest.json").read_text())
            == json.loads((out / "seed-0" / "eval_pi-b3" / "manifest.json").read_text()))
    # The teleop budget reuses trials only when its weights are another teleop evaluation's.
    ids = {b: load_checkpoint(st0.checkpoint("teleop", b)).checkpoint_id for b in (3, 6, 9)}
    st0.records["eval_teleop-b9"].done = False
    st0.run(only=["eval_teleop-b9"])
    rec = json.loads((out / "seed-0" / "study.json").read_text())["stages"]
    assert ("reused_from" in rec["eval_teleop-b9"]["summary"]) == (ids[9] in (ids[3], ids[6]))


@pytest.mark.slow
@pytest.mark.timeout(900)          # a toy study, a tuned preset and two ablation trainings: ~2 min on 2 idle cores
def test_generalisation_and_ablation_sections(tmp_path):
    """The optional stages: a bottle preset (the teacher tuned on it, both policies unchanged) and
    Π_PI without an input, each a section of the report; adding an input runs only its stages."""
    from squeezelab.agents.act.policy import ACTAgent

    out = tmp_path / "study"
    console = Console(file=open(tmp_path / "log.txt", "w"), width=120)
    cfg = tiny_cfg()
    cfg.agents.act.runtime = "torch"
    plan = StudyPlan(**{**TINY_PLAN.__dict__, "presets": ("hot-sauce-150",), "preset_trials": 2,
                        "ablate": ("tactile",)})
    study = Study(cfg, out, plan, seed=0, console=console, quiet=True)
    assert study.plan_problem() is None
    assert study.stages[-4:] == ["gen_hot-sauce-150", "train_pi-no-tactile", "eval_pi-no-tactile", "report"]
    text = study.run().read_text()

    rows = {r["agent"]: r for r in json.loads((out / "gen_hot-sauce-150" / "rows.json").read_text())}
    assert set(rows) == {"PI", "Π PI", "Π Teleop"}
    for r in rows.values():
        assert r["trials"] == 2 and len(r["sigma_trials"]) <= 2
    assert rows["PI"]["note"].startswith("tuned:")
    # the policies ran on the preset's bottle: its trials say so
    import h5py
    ep = sorted((out / "gen_hot-sauce-150" / "hot-sauce-150" / "act-PI").glob("episode_*.hdf5"))[0]
    with h5py.File(ep, "r") as f:
        assert f.attrs["agent"] == "act"
        assert json.loads(f.attrs["config"])["sim"]["bottle"]["preset"] == "hot-sauce-150"
    # the ablated policy really lacks the input; the reference is Π_PI at the same budget
    abl = ACTAgent.from_checkpoint(out / "ckpt_pi-no-tactile", runtime="torch")
    full = ACTAgent.from_checkpoint(out / "ckpt_pi", runtime="torch")
    assert abl.spec.drop_inputs == ("tactile",) and full.spec.drop_inputs == ()
    assert list((out / "eval_pi-no-tactile").glob("episode_*.hdf5"))
    assert "## Out-of-distribution bottles" in text and "| hot-sauce-150 |" in text
    assert "## Input ablation" in text and "| without tactile |" in text and "| all (Π_PI at 6 steps) |" in text

    # a second input: only its training and evaluation (and the report) run
    more = StudyPlan(**{**plan.__dict__, "ablate": ("tactile", "opening")})
    again = Study(cfg, out, more, seed=0, console=console, quiet=True)
    assert [s for s in again.stages if not again.is_done(s)] == ["train_pi-no-opening", "eval_pi-no-opening",
                                                                  "report"]
    # the ablation budget must be one Π_PI is evaluated at
    off = Study(cfg, out, StudyPlan(**{**plan.__dict__, "ablation_steps": 4}), seed=0, console=console, quiet=True)
    assert "--ablation-steps 4" in (off.plan_problem() or "")
    bad = Study(cfg, out, StudyPlan(**{**plan.__dict__, "presets": ("no-such-bottle",)}), seed=0, console=console,
                quiet=True)
    assert "no-such-bottle" in (bad.plan_problem() or "")


def test_presets_and_ablation_parse():
    from squeezelab.config import bottle_presets
    from squeezelab.reproduce import _dropped, _split_budget, parse_ablation, parse_presets

    assert parse_presets("all") == tuple(bottle_presets()) and parse_presets("ketchup-500,") == ("ketchup-500",)
    for bad in ("", "nope", "ketchup-500,ketchup-500"):
        with pytest.raises(ValueError, match="--generalise"):
            parse_presets(bad)
    assert parse_ablation("all") == ("image", "tactile", "opening") and parse_ablation("image") == ("image",)
    for bad in ("", "pressure", "image,image"):
        with pytest.raises(ValueError, match="--ablate"):
            parse_ablation(bad)
    assert _split_budget("eval_teleop-b2500") == ("eval_teleop", 2500)
    assert _split_budget("eval_pi-no-image") == ("eval_pi-no-image", None)
    assert _dropped("train_pi-no-opening") == "opening" and _dropped("eval_pi") is None


def test_profiles_seeds_and_budgets_parse():
    from squeezelab.reproduce import PROFILES, parse_budgets, parse_seeds

    assert parse_seeds("3") == [0, 1, 2] and parse_seeds("3", base=5) == [5, 6, 7]
    assert parse_seeds("0,4,7") == [0, 4, 7] and parse_seeds("4,") == [4]
    for bad in ("", "a", "1,1", "-1"):
        with pytest.raises(ValueError, match="--seeds"):
            parse_seeds(bad)
    assert parse_budgets("auto", PROFILES["cpu"]) == (500, 1000, 2500, 10000)
    assert parse_budgets("2500,1000,10000", PROFILES["cpu"]) == (1000, 2500, 10000)
    for bad in ("1000", "x,2", "0,5"):
        with pytest.raises(ValueError, match="--budget-curve"):
            parse_budgets(bad, PROFILES["cpu"])
    assert PROFILES["paper"].device == "cuda" and "rig.camera.width=480" in PROFILES["paper"].sets


def test_reproduce_cli_refuses_in_one_line(tmp_path, capsys):
    from squeezelab.cli import main

    def run(*args: str) -> tuple[int, str]:
        code = main(["reproduce", "--out", str(tmp_path / "s"), *args])
        cap = capsys.readouterr()
        return code, " ".join((cap.out + cap.err).split())       # the console wraps long lines

    code, out = run("--profile", "nope")
    assert code == 2 and "--profile 'nope'" in out
    code, out = run("--seeds", "1,1")
    assert code == 2 and "given twice" in out
    code, out = run("--budget-curve", "100,300")
    assert code == 2 and "multiples of agents.act.val_every (250)" in out
    code, out = run("--ablate", "pressure")
    assert code == 2 and "--ablate 'pressure'" in out
    code, out = run("--generalise", "no-such-bottle")
    assert code == 2 and "no-such-bottle" in out
    code, out = run("--ablate", "image", "--ablation-steps", "1000")
    assert code == 2 and "--ablation-steps 1000" in out
    if not torch.cuda.is_available():
        code, out = run("--profile", "paper")
        assert code == 2 and "no CUDA GPU" in out and "--device cpu" in out
    assert not (tmp_path / "s" / "study.json").exists()


def test_a_failing_stage_ends_in_one_line_naming_it(tmp_path, capsys, monkeypatch):
    """A stage that raises ends `reproduce` with exit 1 and one line naming the stage; a bug's
    traceback is kept in the study folder; squeezelab's own errors are passed on with the stage's name."""
    from squeezelab.cli import main
    from squeezelab.training.data import DatasetError

    raised: dict[str, BaseException] = {}

    def failing(self, stage):
        def run(tick):
            raise raised["error"]
        return run

    monkeypatch.setattr(Study, "_stage_function", failing)
    out = tmp_path / "s"

    def run_cli() -> tuple[int, str]:
        code = main(["reproduce", "--profile", "quick", "--out", str(out)])
        cap = capsys.readouterr()
        return code, " ".join((cap.out + cap.err).split())

    raised["error"] = KeyError("frame_index")
    code, text = run_cli()
    assert code == 1, text
    assert "manual failed: KeyError: 'frame_index'" in text and "Traceback" not in text
    log = (out / "manual.error.txt").read_text()
    assert "Traceback" in log and "KeyError: 'frame_index'" in log and "in run" in log

    raised["error"] = DatasetError("pi: no complete trial")
    code, text = run_cli()
    assert code == 1 and "manual: pi: no complete trial" in text and "failed:" not in text
    assert not Study(tiny_cfg(), out, TINY_PLAN, seed=0, console=Console(file=open(tmp_path / "log", "w")),
                     quiet=True).is_done("manual")


# ---------------------------------------------------------------------------
# One driver per study folder; study.json and the report whole or not at all
# ---------------------------------------------------------------------------


def _holder(code: str):
    """A child process that runs ``code`` (taking a lock), says so, and waits until killed."""
    import os
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(repo), os.environ.get("PYTHONPATH", "")])}
    p = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code) + "\nimport sys\nprint('held', flush=True)\n"
                          "sys.stdin.read()\n"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    assert p.stdout.readline().strip() == "held"
    return p


def _all_stages_instant(monkeypatch):
    def instant(self, stage):
        return lambda tick: {"ran": stage}
    monkeypatch.setattr(Study, "_stage_function", instant)


def test_a_second_reproduce_into_the_same_folder_is_refused_naming_the_holder(tmp_path, capsys, monkeypatch):
    from squeezelab.cli import main

    _all_stages_instant(monkeypatch)
    out = tmp_path / "s"
    holder = _holder(f"from squeezelab.reproduce import lock_study\nlock = lock_study({str(out)!r})")
    try:
        code = main(["reproduce", "--profile", "quick", "--out", str(out)])
    finally:
        holder.kill()
        holder.wait(10)
    err = " ".join(capsys.readouterr().err.split())
    assert code == 2 and "being written by another reproduce" in err and f"pid {holder.pid}" in err
    assert not (out / "study.json").exists()
    # the holder gone, the same command runs (and a Study run alone takes the lock itself)
    assert main(["reproduce", "--profile", "quick", "--out", str(out)]) == 0
    state = json.loads((out / "study.json").read_text())
    assert all(r["done"] for r in state["stages"].values())


def test_study_json_is_replaced_whole_and_a_killed_runs_temporaries_are_cleaned(tmp_path, monkeypatch):
    _all_stages_instant(monkeypatch)
    out = tmp_path / "s"
    (out / "figures").mkdir(parents=True)
    (out / ".study.json.4242.tmp").write_text('{"half')                        # a run killed while saving
    (out / "figures" / ".histograms.png.4242.partial.png").write_bytes(b"half")
    console = Console(file=open(tmp_path / "log.txt", "w"))
    saved: list[str] = []
    import squeezelab.reproduce as rep
    real = rep.atomic_write_text
    monkeypatch.setattr(rep, "atomic_write_text", lambda p, t: (saved.append(str(p)), real(p, t)))
    Study(tiny_cfg(), out, TINY_PLAN, seed=0, console=console, quiet=True).run()
    assert saved.count(str(out / "study.json")) == len(STAGES)                # every save atomic
    assert sorted(p.name for p in out.iterdir()) == ["figures", "study.json"]
    assert list((out / "figures").iterdir()) == []
    assert set(json.loads((out / "study.json").read_text())["stages"]) == set(STAGES)


def test_an_unfinished_stage_that_another_run_writes_is_not_removed(tmp_path):
    from squeezelab.outputs import OutputBusy

    out = tmp_path / "s"
    manual = out / "manual"
    manual.mkdir(parents=True)
    (manual / "episode_0000.hdf5").write_bytes(b"someone's trial")
    holder = _holder(f"""
        import fcntl, os
        fd = os.open({str(manual / '.lock')!r}, os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX)
    """)
    try:
        study = Study(tiny_cfg(), out, TINY_PLAN, seed=0, console=Console(file=open(tmp_path / "log", "w")),
                      quiet=True)
        with pytest.raises(OutputBusy, match="manual is being written"):
            study.run(only=["manual"])
    finally:
        holder.kill()
        holder.wait(10)
    assert (manual / "episode_0000.hdf5").read_bytes() == b"someone's trial"
    assert not study.is_done("manual")


def test_a_report_figure_is_replaced_whole_or_left_as_it_was(tmp_path):
    from squeezelab.reproduce_report import _replacing

    fig = tmp_path / "figures" / "histograms.png"
    fig.parent.mkdir()
    fig.write_bytes(b"the last report's figure")
    with pytest.raises(RuntimeError):
        with _replacing(fig) as tmp:
            assert tmp.suffix == ".png" and tmp.parent == fig.parent
            tmp.write_bytes(b"half")
            raise RuntimeError("drawing failed")
    assert fig.read_bytes() == b"the last report's figure" and sorted(fig.parent.iterdir()) == [fig]
    with _replacing(fig) as tmp:
        tmp.write_bytes(b"new")
    assert fig.read_bytes() == b"new" and sorted(fig.parent.iterdir()) == [fig]
