"""The report of ``squeezelab reproduce``: our table beside the paper's, the figures, the honest comparison.

The trials are scored by :mod:`squeezelab.scoring` (the same σ, discard window
and left-out rules as ``squeezelab score``); the paper's figures come from
:mod:`squeezelab.paper`.  This module does not import :mod:`squeezelab.reproduce`:
it takes any object with the few attributes of :class:`StudyLike`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Protocol

import numpy as np

from squeezelab import __version__, paper
from squeezelab.config import Config
from squeezelab.episodes import list_episodes
from squeezelab.scoring import ScoreReport, auc_better, bootstrap_auc, build_report, gaussian_p_better, score_paths


class StudyLike(Protocol):
    """What the report reads of a study (:class:`squeezelab.reproduce.Study` is one)."""

    out: Path
    seed: int
    plan: Any          # .quick, .constant_speed
    cfg: Config
    records: Mapping[str, Any]   # stage -> record with .seconds and .summary

    def folder(self, stage: str) -> Path: ...


#: The stages whose trials the report scores, in the table's order, and the paper dataset each one is.
DATASETS: dict[str, str] = {
    "manual": paper.MANUAL,
    "pi": paper.PI,
    "teleop": paper.TELEOP,
    "eval_pi": paper.ACT_PI,
    "eval_teleop": paper.ACT_TELEOP,
}


def _score_stages(study: StudyLike) -> tuple[dict[str, dict[str, Any]], ScoreReport | None]:
    """Score every stage's folder with :func:`squeezelab.scoring.score_paths` (grouped by folder).

    Returns, per stage, the σ of its scored trials, their paths, how many trial files there
    were and how many were scored; and the report itself (None when no folder exists)."""
    folders = {stage: study.folder(stage) for stage in DATASETS}
    present = [str(f) for f in folders.values() if f.exists()]
    report = score_paths(present, by="dataset") if present else None
    data: dict[str, dict[str, Any]] = {}
    for stage, folder in folders.items():
        key = str(folder)
        if report is None or not folder.exists():
            data[stage] = {"scores": np.array([]), "paths": [], "n": 0, "complete": 0}
            continue
        scored = [t for t in report.trials if t.dataset == key]
        left = [x for x in report.left_out if x.dataset == key]
        data[stage] = {"scores": np.array([t.sigma_pa for t in scored]), "paths": [Path(t.path) for t in scored],
                       "n": len(scored) + len(left), "complete": len(scored)}
    return data, report


def _fmt(x: float | None, f: str = ".0f") -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:{f}}"


def _pm(a: np.ndarray) -> str:
    if not len(a):
        return "—"
    sd = a.std(ddof=1) if len(a) > 1 else 0.0
    return f"{a.mean():.0f} ± {sd:.0f}"


def write_report(study: StudyLike) -> Path:
    out = study.out
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    data, scored = _score_stages(study)
    discard = scored.discard_s if scored is not None else paper.DISCARD_S

    lines: list[str] = []
    w = lines.append
    w("# squeezelab reproduce: the study on the simulated rig\n")
    w(f"software {__version__}; seed {study.seed}; plan {'quick' if study.plan.quick else 'full'}; "
      f"rig `{study.cfg.rig.name}` ({'simulated' if study.cfg.rig.all_sim else 'real'})\n")
    w(f"## Scores (σ of the bottle pressure after the first {discard:g} s, Pa; complete trials)\n")
    w("| dataset | trials (complete) | σ mean ± sd | best | paper: trials | paper: σ mean ± sd | paper: best |")
    w("|---|---|---|---|---|---|---|")
    for ds, key in DATASETS.items():
        d, p = data[ds], paper.DATASETS[key]
        paper_pm = f"{p.mean:.0f} ± {p.sd:.0f}" if p.mean is not None and p.sd is not None else "—"
        best = _fmt(float(d["scores"].min())) if len(d["scores"]) else "—"
        w(f"| {p.label} | {d['n']} ({d['complete']}) | {_pm(d['scores'])} | {best} | {p.n} | {paper_pm} | "
          f"{_fmt(p.best)} |")
    w("")

    a, b = data["eval_pi"]["scores"], data["eval_teleop"]["scores"]
    w("## Π_PI against Π_Teleop\n")
    if len(a) >= 2 and len(b) >= 2:
        g = gaussian_p_better(float(a.mean()), float(a.std(ddof=1)), float(b.mean()), float(b.std(ddof=1)))
        auc = auc_better(a, b)
        lo, hi = bootstrap_auc(a, b)
        w("| P[Π_PI scores better than Π_Teleop] | ours | paper |")
        w("|---|---|---|")
        w(f"| Gaussian, Φ((μ_T − μ_PI) / √(σ_PI² + σ_T²)) | {g:.0%} | {paper.P_PI_BETTER:.0%} |")
        w(f"| empirical (Mann–Whitney AUC), 95 % bootstrap interval | {auc:.0%} [{lo:.0%}, {hi:.0%}] | — |")
        w("")
        verdict = ("matches the paper's ordering: the policy trained on PI demonstrations scores better"
                   if a.mean() < b.mean() else
                   "does **not** match the paper's ordering: the policy trained on PI demonstrations does not "
                   "score better than the one trained on teleoperation")
        w(f"On this run the comparison {verdict} (mean σ {a.mean():.0f} vs {b.mean():.0f} Pa).\n")
    else:
        w("Not enough complete evaluation trials to compare the policies.\n")

    m, t = data["manual"]["scores"], data["teleop"]["scores"]
    w("## Teleoperation against the best manual trial\n")
    if len(m) and len(t):
        best_m = float(m.min())
        share = float((t < best_m).mean())
        share_paper_ref = float((t < paper.BEST_MANUAL_PA).mean())
        w(f"{share:.0%} of the teleop demonstrations score better than the best manual trial ({best_m:.0f} Pa); "
          f"the paper: {paper.TELEOP_BEATS_BEST_MANUAL:.0%} (best manual {paper.BEST_MANUAL_PA:.0f} Pa). "
          f"Against the paper's {paper.BEST_MANUAL_PA:.0f} Pa: {share_paper_ref:.0%}.\n")
    else:
        w("No manual or teleop trials to compare.\n")

    # Figures
    w("## Figures\n")
    made = _figures(study, data, scored, figs)
    for title, rel in made:
        w(f"![{title}]({rel})\n")
    if not made:
        w("(matplotlib is not installed: `pip install 'squeezelab[plot]'` for the figures)\n")

    w("## Stages\n")
    w("| stage | seconds | summary |")
    w("|---|---|---|")
    for stage, rec in study.records.items():
        summ = ", ".join(f"{k} {v}" for k, v in rec.summary.items())
        w(f"| {stage} | {rec.seconds:.0f} | {summ} |")
    w("")
    w("## Discussion\n")
    w(_discussion(data))
    w("## Reproducibility\n")
    w(f"Seeds: manual {study.seed}, PI {study.seed + 1}, teleop {study.seed + 2}, evaluations {study.seed + 3} "
      f"(the same bottles for both policies), constant speed {study.seed + 5}; ACT training seed {study.seed}. "
      f"Software {__version__}. Run again with the same command to keep finished stages.\n")
    w("<details><summary>effective config</summary>\n\n```toml")
    w(study.cfg.to_toml().rstrip())
    w("```\n</details>\n")
    path = out / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def _figures(study: StudyLike, data: dict[str, dict[str, Any]], scored: ScoreReport | None,
             figs: Path) -> list[tuple[str, str]]:
    try:
        from squeezelab.plots import PlotsUnavailable, score_histograms, trial_figure
    except ImportError:
        return []
    made: list[tuple[str, str]] = []
    try:
        if scored is not None and scored.trials:
            # the same scored trials, grouped by agent: one panel per paper dataset, with its figures
            report = build_report(scored.trials, scored.left_out, by="agent", discard=scored.discard_s,
                                  reference="paper")
            score_histograms(report, figs / "histograms.png")
            made.append(("score histograms (25 Pa bins, > 400 gathered)", "figures/histograms.png"))
        pi = data["pi"]
        if len(pi["scores"]):
            typical = pi["paths"][int(np.argsort(pi["scores"])[len(pi["scores"]) // 2])]
            trial_figure(typical, figs / "pi_trial.png")
            made.append((f"a typical PI trial ({typical.name})", "figures/pi_trial.png"))
        const = list_episodes(study.folder("constant")) if study.folder("constant").exists() else []
        if const:
            trial_figure(const[0], figs / "constant_trial.png")
            made.append((f"constant {study.plan.constant_speed:g} mm/s from the start: the pressure drifts",
                         "figures/constant_trial.png"))
    except PlotsUnavailable:
        return made
    return made


def _discussion(data: dict[str, dict[str, Any]]) -> str:
    def mean(ds: str) -> float:
        s = data[ds]["scores"]
        return float(s.mean()) if len(s) else math.nan

    def theirs(ds: str) -> str:
        return f"{paper.DATASETS[DATASETS[ds]].mean:.0f}"

    parts = []
    parts.append(
        f"The demonstrations were calibrated to the paper before any policy was trained: PI {mean('pi'):.0f} Pa "
        f"(paper {theirs('pi')}), teleop {mean('teleop'):.0f} Pa (paper {theirs('teleop')}), "
        f"manual {mean('manual'):.0f} Pa mean. "
        "The learned policies were then trained and evaluated once, and their scores are reported as measured."
    )
    if math.isfinite(mean("eval_pi")) and math.isfinite(mean("eval_teleop")):
        parts.append(
            f"Π_PI scored {mean('eval_pi'):.0f} Pa and Π_Teleop {mean('eval_teleop'):.0f} Pa "
            f"(paper {theirs('eval_pi')} and {theirs('eval_teleop')}). "
            "Differences from the paper have several candidate causes that this run does not separate: far fewer "
            "training steps than a GPU affords (a 2-core CPU budget), a smaller wrist image (72x96 against 340x480), "
            "a rendered camera whose stream is a few pixels wide, and a simulated fingertip whose forces carry the "
            "pressure only through the contact patch. A policy that imitates the PI teacher well should approach "
            "the teacher's score; one that imitates the human should approach the human's."
        )
    return " ".join(parts) + "\n"
