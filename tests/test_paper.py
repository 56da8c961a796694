"""squeezelab.paper: the paper's numbers live in one module, with one set of dataset keys,
and scoring, reproduce, its report and the calibration read them from there."""

from __future__ import annotations

import ast
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from fakes.trials import RATE, write_trial
from squeezelab import metrics, paper, reproduce, reproduce_report, scoring
from squeezelab.config import load_config
from squeezelab.episodes import episode_name
from squeezelab.paper import PaperFigures

ROOT = Path(__file__).resolve().parents[1]


def test_the_paper_numbers_as_the_paper_writes_them() -> None:
    # Transcribed by hand from /work/shared/paper/*.tex ("Agent Comparison", "Data Collection Protocol").
    table = {k: (v.n, v.mean, v.sd, v.best) for k, v in paper.DATASETS.items()}
    assert table == {
        "manual": (34, None, None, 105.0),
        "teleop": (42, 126.0, 58.0, None),
        "pi": (42, 30.0, 7.0, None),
        "act:teleop": (32, 144.0, 56.0, None),
        "act:pi": (32, 93.0, 30.0, None),
    }
    assert set(paper.ORDER) == set(paper.DATASETS) and len(paper.ORDER) == 5
    assert paper.DISCARD_S == 2.0 and paper.P_PI_BETTER == 0.78 and paper.TELEOP_BEATS_BEST_MANUAL == 0.40
    # Φ((144 − 93) / √(30² + 56²)) = Φ(0.8028) = 0.789: the paper truncates it to 78 %.
    g = scoring.gaussian_p_better(93.0, 30.0, 144.0, 56.0)
    assert math.floor(100 * g) / 100 == paper.P_PI_BETTER


def test_scoring_uses_the_paper_module_and_its_keys() -> None:
    assert scoring.PAPER is paper.DATASETS
    assert scoring.PAPER_P_BETTER is paper.P_BETTER
    assert scoring.PAPER_BEATS_BEST is paper.BEATS_BEST
    assert scoring.BIN_WIDTH_PA == paper.HIST_BIN_WIDTH_PA and scoring.BIN_CAP_PA == paper.HIST_CAP_PA
    assert metrics.DISCARD_S is paper.DISCARD_S
    # Every trial that matches a paper dataset matches one of these keys, and each key is reachable.
    keys = {scoring.reference_key(a, t) for a, t in
            [("manual", None), ("teleop", None), ("pi", None), ("act", "pi"), ("act", "teleop")]}
    assert keys == set(paper.DATASETS)
    for pair in list(paper.P_BETTER) + list(paper.BEATS_BEST):
        assert set(pair) <= set(paper.DATASETS)


def test_reproduce_and_its_report_use_the_paper_module() -> None:
    assert not hasattr(reproduce, "PAPER")              # no second copy with other keys
    assert set(reproduce_report.DATASETS.values()) == set(paper.DATASETS)
    assert set(reproduce_report.DATASETS) <= set(reproduce.STAGES)
    plan = reproduce.StudyPlan()
    assert (plan.pi_trials, plan.teleop_trials, plan.eval_trials) == (42, 42, 32)
    assert (plan.pi_bottles, plan.eval_bottles, plan.manual_people, plan.constant_speed) == (5, 4, 5, 0.6)


def _imports(path: Path) -> set[str]:
    """Every module a file imports, anywhere in it (functions and TYPE_CHECKING blocks included)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return found


def test_no_import_cycles_left_between_these_modules() -> None:
    assert "squeezelab.reproduce" not in _imports(ROOT / "squeezelab" / "reproduce_report.py")
    assert "squeezelab.sim.engine" not in _imports(ROOT / "squeezelab" / "sim" / "physics.py")
    assert not {m for m in _imports(ROOT / "squeezelab" / "paper.py") if m.startswith("squeezelab")}
    base = _imports(ROOT / "agents" / "base.py")
    assert "squeezelab.agents.registry" not in base and "squeezelab.agents.pi" not in base


def _study(tmp_path: Path) -> SimpleNamespace:
    folders = {s: tmp_path / s for s in reproduce.STAGES}
    plan = SimpleNamespace(quick=True, profile="quick", constant_speed=0.6, budgets=(), presets=(), ablate=())
    return SimpleNamespace(out=tmp_path, seed=0, plan=plan, device="cpu", cfg=load_config(None), records={},
                           folder=lambda stage: folders[stage], stage_seed=lambda k: k,
                           eval_stage=lambda policy, budget=None: f"eval_{policy}", budget_list=lambda: [150])


def test_the_report_scores_with_scoring_and_prints_the_paper_module(tmp_path: Path, monkeypatch) -> None:
    study = _study(tmp_path)
    pi = study.folder("pi")
    pi.mkdir()
    t = np.arange(150) / RATE                               # 0 .. 9.93 s
    # Before the discard window a huge transient; after it ±10 Pa alternating: σ = 10 exactly.
    p = np.where(t < paper.DISCARD_S, 150_000.0, 101_000.0 + 10.0 * (-1.0) ** np.arange(len(t)))
    write_trial(pi / episode_name(0), t, p)
    write_trial(pi / episode_name(1), t, p + 10.0 * (-1.0) ** np.arange(len(t)), trial=1)   # ±20 Pa: σ = 20
    write_trial(pi / episode_name(2), t, p, complete=False, stop_reason="interrupted", trial=2)
    # A changed paper figure shows in the report and in scoring alike: both read the same table.
    monkeypatch.setitem(paper.DATASETS, "act:pi", PaperFigures("Π_PI", 31, 91.0, 29.0, None))
    assert scoring.PAPER["act:pi"].mean == 91.0
    text = reproduce_report.write_report(study).read_text(encoding="utf-8")
    rows: dict[str, str] = {}
    for line in text.splitlines():            # the scores table comes first (later tables reuse the labels)
        if line.startswith("| "):
            rows.setdefault(line.split("|")[1].strip(), line)
    # PI: 3 trial files, 2 scored (the incomplete one is left out), σ 10 and 20:
    # mean 15, sd (ddof 1) √50 = 7.07, best 10; beside the paper's 42 trials, 30 ± 7.
    assert rows["PI"].startswith("| PI | 3 (2) | 15 ± 7 | 10 | 42 | 30 ± 7 |"), rows["PI"]
    assert "| 31 | 91 ± 29 |" in rows["Π_PI"] and "| 0 (0) |" in rows["Π_PI"]
    assert "| Manual | 0 (0) | — | — | 34 | — | 105 |" in text
    assert f"after the first {paper.DISCARD_S:g} s" in text
