"""The report of ``squeezelab reproduce``: our table beside the paper's, the figures, the honest comparison.

The trials are scored by :mod:`squeezelab.scoring` (the same σ, discard window
and left-out rules as ``squeezelab score``); the paper's figures come from
:mod:`squeezelab.paper`.  This module does not import :mod:`squeezelab.reproduce`:
it takes any object with the few attributes of :class:`StudyLike`.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
from pathlib import Path
from typing import Any, Iterator, Mapping, Protocol

import numpy as np

from squeezelab import __version__, paper
from squeezelab.config import Config
from squeezelab.episodes import list_episodes
from squeezelab.outputs import atomic_write_text, make_dir, write_error
from squeezelab.scoring import (
    ScoreReport, auc_better, bootstrap_auc, build_report, gaussian_p_better, score_paths, seeds_auc,
)


class StudyLike(Protocol):
    """What the report reads of a study (:class:`squeezelab.reproduce.Study` is one)."""

    out: Path
    seed: int
    plan: Any          # .quick, .profile, .constant_speed, .budgets, .presets, .preset_trials, .ablate
    cfg: Config
    device: str
    records: Mapping[str, Any]   # stage -> record with .seconds and .summary

    def folder(self, stage: str) -> Path: ...

    def stage_seed(self, offset: int) -> int: ...

    def eval_stage(self, policy: str, budget: int | None = None) -> str: ...

    def budget_list(self) -> list[int]: ...

    def preset_stage(self, preset: str) -> str: ...

    def ablation_stage(self, kind: str, dropped: str) -> str: ...

    @property
    def ablation_budget(self) -> int: ...


class SeedsLike(Protocol):
    """What the report over seeds reads (:class:`squeezelab.reproduce.SeedStudies` is one)."""

    out: Path
    seeds: list[int]
    studies: list[Any]   # StudyLike, one per seed
    cfg: Config
    plan: Any
    device: str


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


@contextlib.contextmanager
def _replacing(path: Path) -> Iterator[Path]:
    """A temporary beside ``path`` with its suffix (matplotlib picks the format by it) that replaces
    ``path`` when the block ends without an error and wrote it; else it is removed.  The report's
    files are the study's to replace: the run that writes them holds the study folder's lock."""
    path = Path(path)
    make_dir(path.parent)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial{path.suffix}")
    try:
        yield tmp
        if tmp.exists():
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, path)
    except OSError as e:
        raise write_error(path, e) from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def write_report(study: StudyLike) -> Path:
    out = study.out
    figs = out / "figures"
    make_dir(figs)
    data, scored = _score_stages(study)
    discard = scored.discard_s if scored is not None else paper.DISCARD_S

    lines: list[str] = []
    w = lines.append
    w("# squeezelab reproduce: the study on the simulated rig\n")
    w(f"software {__version__}; seed {study.seed}; profile `{study.plan.profile}`; device {study.device}; "
      f"rig `{study.cfg.rig.name}` ({'simulated' if study.cfg.rig.all_sim else 'real'}); camera "
      f"{study.cfg.rig.camera.height}x{study.cfg.rig.camera.width}; training {study.budget_list()[-1]:,} steps\n")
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

    if study.plan.budgets:
        w(_budget_section([study], figs))

    w(_rollout_section(study, figs))
    if study.plan.presets:
        w(_generalisation_section([study]))
    if study.plan.ablate:
        w(_ablation_section([study]))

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
    w(f"Seeds: manual {study.stage_seed(0)}, PI {study.stage_seed(1)}, teleop {study.stage_seed(2)}, evaluations "
      f"{study.stage_seed(3)} (the same bottles for both policies and every budget), constant speed "
      f"{study.stage_seed(5)}; ACT training seed {study.seed}. Software {__version__}. Run again with the same "
      "command to keep finished stages.\n")
    return _write(lines, study.cfg, out / "report.md")


def _write(lines: list[str], cfg: Config, path: Path) -> Path:
    """A report's last part, the effective config (folded), and the file itself."""
    lines += ["<details><summary>effective config</summary>\n\n```toml", cfg.to_toml().rstrip(), "```\n</details>\n"]
    atomic_write_text(path, "\n".join(lines))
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
            with _replacing(figs / "histograms.png") as tmp:
                score_histograms(report, tmp)
            made.append(("score histograms (25 Pa bins, > 400 gathered)", "figures/histograms.png"))
        pi = data["pi"]
        if len(pi["scores"]):
            typical = pi["paths"][int(np.argsort(pi["scores"])[len(pi["scores"]) // 2])]
            with _replacing(figs / "pi_trial.png") as tmp:
                trial_figure(typical, tmp)
            made.append((f"a typical PI trial ({typical.name})", "figures/pi_trial.png"))
        const = list_episodes(study.folder("constant")) if study.folder("constant").exists() else []
        if const:
            with _replacing(figs / "constant_trial.png") as tmp:
                trial_figure(const[0], tmp)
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


# ---------------------------------------------------------------------------
# Budget curve, rollouts, and the report over seeds
# ---------------------------------------------------------------------------


def _folder_scores(folder: Path) -> np.ndarray:
    """σ of a folder's scored trials (the same rules as ``squeezelab score``); empty if none."""
    if not folder.exists():
        return np.array([])
    report = score_paths([str(folder)], by="dataset")
    return np.array([t.sigma_pa for t in report.trials])


def _budget_section(studies: list[Any], figs: Path) -> str:
    """σ of each policy and P[Π_PI better] against the training budget, over the studies (seeds)."""
    budgets = studies[0].budget_list()
    lines = ["## Training-budget curve\n",
             f"Each training ran to {budgets[-1]:,} steps and kept the best checkpoint of every budget on the way "
             "(the optimiser has no schedule, so the first k steps of the run are a k-step run); every budget was "
             f"evaluated on the same bottles. {len(studies)} seed(s): σ is the mean over all evaluation trials "
             "± the sd between seeds' means (one seed: between trials); P as in the comparison above. "
             "\"Kept at step\" is the step of the checkpoint each budget kept, per seed (Π_PI / Π_Teleop): where "
             "the validation L1 did not improve, a budget keeps a smaller one's checkpoint and scores the same "
             "on the same bottles.\n",
             "| training steps | samples seen | kept at step (Π_PI / Π_Teleop) | Π_PI σ (Pa) | Π_Teleop σ (Pa) "
             "| P[Π_PI better] [95 %] |",
             "|---|---|---|---|---|---|"]
    curve: list[tuple[int, float, float, float, float, float]] = []
    for b in budgets:
        per = [(_folder_scores(st.folder(st.eval_stage("pi", b))), _folder_scores(st.folder(st.eval_stage("teleop", b))))
               for st in studies]
        cells = []
        means = []
        for side in (0, 1):
            arrays = [p[side] for p in per if len(p[side])]
            if not arrays:
                cells.append("—")
                means.append((math.nan, math.nan))
                continue
            pooled = np.concatenate(arrays)
            spread = (np.std([a.mean() for a in arrays], ddof=1) if len(arrays) > 1
                      else (pooled.std(ddof=1) if len(pooled) > 1 else 0.0))
            cells.append(f"{pooled.mean():.0f} ± {spread:.0f} (n {len(pooled)})")
            means.append((float(pooled.mean()), float(spread)))
        est, lo, hi = _p_estimate(per, len(studies))      # every seed evaluated both policies, else NaN
        p_cell = _p_text(est, lo, hi)
        batch = studies[0].cfg.agents.act.batch_size
        kept = " / ".join(", ".join(_kept_step(st, policy, b) for st in studies) for policy in ("pi", "teleop"))
        lines.append(f"| {b:,} | {b * batch:,} | {kept} | {cells[0]} | {cells[1]} | {p_cell} |")
        curve.append((b, *means[0], *means[1], est))
    lines.append("")
    made = _budget_figure(curve, figs / "budget_curve.png")
    if made:
        lines.append("![σ and P against the training budget](figures/budget_curve.png)\n")
    return "\n".join(lines) + "\n"


def _kept_step(study: Any, policy: str, budget: int) -> str:
    """The training step of the checkpoint that an evaluation at ``budget`` loads (the best so far), or —."""
    step = _checkpoint_meta(study, policy, budget).get("step")
    return f"{int(step):,}" if step is not None else "—"


def _checkpoint_meta(study: Any, policy: str, budget: int) -> dict[str, Any]:
    """The metadata of the checkpoint an evaluation of ``policy`` at ``budget`` loads ({} if unreadable)."""
    from squeezelab.agents.act.checkpoint import CheckpointError, resolve

    try:
        path = resolve(study.checkpoint(policy, budget))
        stamp = path.stat().st_mtime_ns
    except (CheckpointError, OSError):
        return {}
    return _meta_at(str(path), stamp)


@functools.lru_cache(maxsize=64)
def _meta_at(path: str, stamp: int) -> dict[str, Any]:
    """One read of a checkpoint for its metadata (``stamp``: its mtime, so a rewritten file is read again)."""
    from squeezelab.agents.act.checkpoint import CheckpointError, load_checkpoint

    try:
        return dict(load_checkpoint(path).meta)
    except (CheckpointError, OSError):
        return {}


def _budget_figure(curve: list[tuple[int, float, float, float, float, float]], path: Path) -> bool:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    steps = np.array([c[0] for c in curve], dtype=float)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9, 3.4))
    for (m, sd), label in (((1, 2), "Π_PI"), ((3, 4), "Π_Teleop")):
        ax.errorbar(steps, [c[m] for c in curve], yerr=[c[sd] for c in curve], marker="o", capsize=3, label=label)
    ax.axhline(paper.DATASETS[paper.ACT_PI].mean, color="C0", ls=":", lw=1, label="paper Π_PI")
    ax.axhline(paper.DATASETS[paper.ACT_TELEOP].mean, color="C1", ls=":", lw=1, label="paper Π_Teleop")
    ax.set_xscale("log")
    ax.set_xlabel("training steps")
    ax.set_ylabel("σ (Pa)")
    ax.legend(fontsize=7)
    bx.plot(steps, [c[5] for c in curve], marker="o", color="k")
    bx.axhline(paper.P_PI_BETTER, color="k", ls=":", lw=1, label="paper")
    bx.axhline(0.5, color="grey", lw=0.5)
    bx.set_xscale("log")
    bx.set_ylim(0, 1)
    bx.set_xlabel("training steps")
    bx.set_ylabel("P[Π_PI better]")
    bx.legend(fontsize=7)
    fig.tight_layout()
    try:
        with _replacing(path) as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
    return True


def _rollout_section(study: Any, figs: Path) -> str:
    """Why Π_Teleop scores as it does against its demonstrations, from the rollouts
    (:mod:`squeezelab.study_analysis`)."""
    from squeezelab.study_analysis import analyse_rollouts, rollout_figure, rollout_section

    folders = {k: study.folder(k) for k in ("pi", "teleop", "eval_pi", "eval_teleop")}
    analysis = analyse_rollouts(folders)
    text = rollout_section(analysis)
    with _replacing(figs / "rollouts.png") as tmp:
        drawn = rollout_figure(analysis, tmp)
    if drawn:
        text += "\n![mean pressure and move from low and from high starts](figures/rollouts.png)\n"
    return text + "\n"


def write_seeds_report(runner: SeedsLike) -> Path:
    """``DIR/report.md`` over the seeds: each seed's row, P[Π_PI better] over seeds with an
    interval for seed and trial variance (:func:`squeezelab.scoring.seeds_auc`), the budget curve."""
    out = runner.out
    figs = out / "figures"
    make_dir(figs)
    studies = runner.studies
    lines: list[str] = []
    w = lines.append
    w("# squeezelab reproduce: the study over seeds\n")
    first = studies[0]
    w(f"software {__version__}; seeds {', '.join(str(s) for s in runner.seeds)}; profile `{runner.plan.profile}`; "
      f"device {runner.device}; rig `{runner.cfg.rig.name}` "
      f"({'simulated' if runner.cfg.rig.all_sim else 'real'}); camera "
      f"{runner.cfg.rig.camera.height}x{runner.cfg.rig.camera.width}; training {first.budget_list()[-1]:,} steps; "
      f"each seed is a whole study (its own demonstrations, trainings and evaluations) in `seed-<s>/`, with its "
      "own report.\n")
    w("## Each seed (σ mean ± sd over complete trials, Pa)\n")
    w("| seed | PI demos | Teleop demos | Π_PI | Π_Teleop | P[Π_PI better] (AUC) [95 % trial bootstrap] | minutes |")
    w("|---|---|---|---|---|---|---|")
    pairs = []
    rows = {}
    for st in studies:
        sc = {k: _folder_scores(st.folder(k)) for k in ("pi", "teleop", "eval_pi", "eval_teleop")}
        rows[st.seed] = sc
        a, b = sc["eval_pi"], sc["eval_teleop"]
        if len(a) and len(b):
            pairs.append((a, b))
            lo, hi = bootstrap_auc(a, b)
            p = f"{auc_better(a, b):.0%} [{lo:.0%}, {hi:.0%}]"
        else:
            p = "—"
        minutes = sum(r.seconds for r in st.records.values()) / 60
        w(f"| {st.seed} | {_pm(sc['pi'])} | {_pm(sc['teleop'])} | {_pm(a)} | {_pm(b)} | {p} | {minutes:.0f} |")
    w("")
    w("## Π_PI against Π_Teleop over the seeds\n")
    if len(pairs) == len(studies) and pairs:
        est, lo, hi = seeds_auc(pairs)
        a_all = np.concatenate([p[0] for p in pairs])
        b_all = np.concatenate([p[1] for p in pairs])
        g = gaussian_p_better(float(a_all.mean()), float(a_all.std(ddof=1)), float(b_all.mean()),
                              float(b_all.std(ddof=1))) if len(a_all) > 1 and len(b_all) > 1 else math.nan
        w("| | ours | paper |")
        w("|---|---|---|")
        w(f"| Π_PI σ, all seeds' trials | {_pm(a_all)} (n {len(a_all)}) | "
          f"{paper.DATASETS[paper.ACT_PI].mean:.0f} ± {paper.DATASETS[paper.ACT_PI].sd:.0f} |")
        w(f"| Π_Teleop σ, all seeds' trials | {_pm(b_all)} (n {len(b_all)}) | "
          f"{paper.DATASETS[paper.ACT_TELEOP].mean:.0f} ± {paper.DATASETS[paper.ACT_TELEOP].sd:.0f} |")
        w(f"| P[Π_PI better], mean of the seeds' AUCs, 95 % two-level bootstrap | {est:.0%} [{lo:.0%}, {hi:.0%}] | "
          f"{paper.P_PI_BETTER:.0%} (Gaussian, one seed) |")
        w(f"| P[Π_PI better], Gaussian on the pooled trials | {_fmt(g * 100, '.0f')}% | {paper.P_PI_BETTER:.0%} |")
        w("")
        w("How the interval is computed: each of 2,000 replicates draws as many seeds as were run, with "
          "replacement; within every drawn seed it resamples that seed's Π_PI and Π_Teleop evaluation trials with "
          "replacement and computes their AUC (P[a Π_PI trial scores lower σ than a Π_Teleop trial], ties ½); "
          "the replicate is the mean over the drawn seeds. The 2.5 and 97.5 percentiles of the replicates are the "
          "interval, so both the seed-to-seed spread (datasets, training) and the trial-to-trial spread within an "
          f"evaluation widen it. With {len(studies)} seed(s) the seed level has few distinct draws: the interval "
          "is a rough one.\n")
        n_better = sum(1 for a, b in pairs if a.mean() < b.mean())
        w(f"Π_PI has the lower mean σ in {n_better} of {len(pairs)} seeds.\n")
    else:
        missing = [st.seed for st in studies if not (len(rows[st.seed]["eval_pi"]) and len(rows[st.seed]["eval_teleop"]))]
        w(f"Seed(s) {', '.join(map(str, missing))} have no scored evaluation trials of both policies (not run yet: "
          "the same command continues; or none complete: see their reports), so there is no comparison over "
          "the seeds.\n")
    if runner.plan.budgets:
        w(_budget_section(studies, figs))
    if runner.plan.presets:
        w(_generalisation_section(studies))
    if runner.plan.ablate:
        w(_ablation_section(studies))
    w(f"The rollout analysis below is seed {first.seed}'s; every seed's report (`seed-<s>/report.md`) has its own.\n")
    w(_rollout_section(first, figs))
    w("## Stages\n")
    w("| seed | stage | seconds | summary |")
    w("|---|---|---|---|")
    for st in studies:
        for stage, rec in st.records.items():
            summ = ", ".join(f"{k} {v}" for k, v in rec.summary.items())
            w(f"| {st.seed} | {stage} | {rec.seconds:.0f} | {summ} |")
    w("")
    w("## Reproducibility\n")
    w("Stage seeds of study seed s: manual 10s, PI 10s+1, teleop 10s+2, evaluations 10s+3, constant speed 10s+5; "
      f"ACT training seed s. Software {__version__}. Run again with the same command to keep finished stages.\n")
    return _write(lines, runner.cfg, out / "report.md")


# ---------------------------------------------------------------------------
# Out-of-distribution bottles and input ablation (the paper's future work)
# ---------------------------------------------------------------------------


def _pooled(arrays: list[np.ndarray]) -> np.ndarray:
    """Every seed's trials in one array (empty when none has any)."""
    arrays = [a for a in arrays if len(a)]
    return np.concatenate(arrays) if arrays else np.array([])


def _pooled_cell(arrays: list[np.ndarray]) -> str:
    """σ over every seed's trials: mean ± sd between trials (n)."""
    pooled = _pooled(arrays)
    return f"{_pm(pooled)} (n {len(pooled)})" if len(pooled) else "—"


def _p_estimate(pairs: list[tuple[np.ndarray, np.ndarray]], n_studies: int) -> tuple[float, float, float]:
    """P[A better than B] over the seeds with its interval (:func:`seeds_auc`); NaNs when a seed lacks trials."""
    if len(pairs) != n_studies or not all(len(a) and len(b) for a, b in pairs):
        return math.nan, math.nan, math.nan
    return seeds_auc(pairs)


def _p_text(est: float, lo: float, hi: float) -> str:
    """A P estimate and its interval as a table cell, — when it could not be computed."""
    return "—" if not math.isfinite(est) else f"{est:.0%} [{lo:.0%}, {hi:.0%}]"


def _p_cell(pairs: list[tuple[np.ndarray, np.ndarray]], n_studies: int) -> str:
    """:func:`_p_estimate` as a table cell."""
    return _p_text(*_p_estimate(pairs, n_studies))


def _gen_rows(study: Any, preset: str) -> dict[str, dict[str, Any]]:
    """One study's rows of one preset (``rows.json`` of its ``gen_`` stage), by agent; {} when not run."""
    path = study.folder(study.preset_stage(preset)) / "rows.json"
    rec = study.records.get(study.preset_stage(preset))
    if not path.exists() or rec is None or not rec.done:
        return {}
    return {r["agent"]: r for r in json.loads(path.read_text(encoding="utf-8"))}


def _generalisation_section(studies: list[Any]) -> str:
    """σ of the tuned PI teacher, Π_PI and Π_Teleop on each bottle preset, over the studies (seeds)."""
    from squeezelab.config import preset_label

    first = studies[0]
    trained_on = first.cfg.sim.bottle.preset or "the configured bottle"
    n_tr = first.plan.preset_trials
    lines = ["## Out-of-distribution bottles\n",
             f"The policies were trained on demonstrations from `{trained_on}` only. On each preset below the PI "
             "teacher was tuned first (`squeezelab tune`: identification, SIMC gains, setpoint offset for the "
             "target flow, grasp width), and its validation trials are its row; then Π_PI and Π_Teleop ran "
             "unchanged on the rig as tuned for that bottle (grasp width and P_init range; the policies never see "
             "the pressure). "
             + (f"{n_tr} trials per preset and agent" if n_tr else "One bottle per preset and agent, until the "
                "refill check finds it empty")
             + f", the same draws on every preset (seed 10s+6); {len(studies)} seed(s), trials pooled. σ in Pa, "
             "mean ± sd between trials; flow is the median of the trials' scale flow (g/s); P as in the "
             "comparison above.\n",
             "| bottle | PI teacher, tuned | Π_PI | Π_Teleop | on the scale (PI / Π_PI / Π_Teleop) | "
             "flow g/s (PI / Π_PI / Π_Teleop) | P[Π_PI better] [95 %] |",
             "|---|---|---|---|---|---|---|"]
    agents = ("PI", "Π PI", "Π Teleop")
    notes: list[str] = []
    if trained_on not in [preset_label(p) for p in first.plan.presets]:
        # the reference: the study's own demonstrations and evaluations on the training bottle
        sc = {k: [_folder_scores(st.folder(k)) for st in studies] for k in ("pi", "eval_pi", "eval_teleop")}
        pairs0 = [(a, b) for a, b in zip(sc["eval_pi"], sc["eval_teleop"])]
        lines.append(f"| {trained_on} (training bottle: the PI demonstrations, as configured, and the main "
                     f"evaluations) | {_pooled_cell(sc['pi'])} | {_pooled_cell(sc['eval_pi'])} | "
                     f"{_pooled_cell(sc['eval_teleop'])} | — | — | {_p_cell(pairs0, len(studies))} |")
    for preset in first.plan.presets:
        per = [_gen_rows(st, preset) for st in studies]
        sig = {a: [np.array(r[a]["sigma_trials"]) for r in per if a in r] for a in agents}
        on = {a: (sum(r[a]["on_scale"] for r in per if a in r), sum(r[a]["trials"] for r in per if a in r))
              for a in agents}
        flows = {a: [r[a]["flow_median"] for r in per if a in r and r[a].get("flow_median") is not None] for a in agents}
        pairs = [(np.array(r["Π PI"]["sigma_trials"]), np.array(r["Π Teleop"]["sigma_trials"]))
                 for r in per if "Π PI" in r and "Π Teleop" in r]
        flow_cell = " / ".join(_fmt(float(np.median(flows[a])), ".2f") if flows[a] else "—" for a in agents)
        on_cell = " / ".join(f"{on[a][0]}/{on[a][1]}" for a in agents)
        w_label = preset_label(preset) + (" (training bottle)" if preset_label(preset) == trained_on else "")
        lines.append(f"| {w_label} | {_pooled_cell(sig['PI'])} | {_pooled_cell(sig['Π PI'])} | "
                     f"{_pooled_cell(sig['Π Teleop'])} | {on_cell} | {flow_cell} | {_p_cell(pairs, len(studies))} |")
        if per and "PI" in per[0]:
            notes.append(f"`{preset_label(preset)}`: {per[0]['PI'].get('note', '')}")
    lines.append("")
    missing = [st.seed for st in studies for p in first.plan.presets if not _gen_rows(st, p)]
    if missing:
        lines.append(f"Not run yet for seed(s) {', '.join(map(str, sorted(set(missing))))}: the same command "
                     "continues.\n")
    if notes:
        lines.append(f"The teacher's tuned settings (seed {first.seed}): " + "; ".join(notes) + ".\n")
    return "\n".join(lines) + "\n"


def _ablation_section(studies: list[Any]) -> str:
    """σ of Π_PI with each input left out against Π_PI with every input, at the same budget."""
    first = studies[0]
    budget = first.ablation_budget
    lines = ["## Input ablation\n",
             f"Π_PI trained again on the same PI demonstrations, with the same seed and config, for {budget:,} "
             "steps, with one input left out (`agents.act.drop_inputs`: the image features, the 2x2 tactile forces "
             "or the gripper opening replaced by zeros before the transformer), and evaluated on the same bottles "
             f"as Π_PI. The reference is Π_PI with every input at {budget:,} steps. {len(studies)} seed(s), "
             "trials pooled; σ in Pa; P[all inputs better] is the chance that a trial of the full policy scores "
             "lower σ than one of the ablated policy (as in the comparison above, two-level bootstrap over "
             "seeds). A higher σ without an input says the policy used it.\n",
             "| inputs | σ mean ± sd (n) | Δσ against all inputs | best val L1 | P[all inputs better] [95 %] |",
             "|---|---|---|---|---|"]
    full = [_folder_scores(st.folder(st.eval_stage("pi", budget))) for st in studies]
    full_all = _pooled(full)
    lines.append(f"| all (Π_PI at {budget:,} steps) | {_pooled_cell(full)} | — | "
                 f"{_val_l1(first, 'train_pi', budget)} | — |")
    for dropped in first.plan.ablate:
        abl = [_folder_scores(st.folder(st.ablation_stage("eval", dropped))) for st in studies]
        abl_all = _pooled(abl)
        delta = (f"{abl_all.mean() - full_all.mean():+.0f}" if len(abl_all) and len(full_all) else "—")
        pairs = [(f, a) for f, a in zip(full, abl)]
        lines.append(f"| without {dropped} | {_pooled_cell(abl)} | {delta} | "
                     f"{_val_l1(first, first.ablation_stage('train', dropped), budget)} | "
                     f"{_p_cell(pairs, len(studies))} |")
    lines.append("")
    return "\n".join(lines) + "\n"


def _val_l1(study: Any, stage: str, budget: int) -> str:
    """A training's best validation L1 at ``budget`` steps (seed 0's study): its record when it ran exactly
    that long, else the checkpoint it kept at that budget on the way (the main Π_PI training)."""
    rec = study.records.get(stage)
    if rec is None or not rec.done:
        return "—"
    if rec.summary.get("steps") == budget:
        return _fmt(rec.summary.get("best_val_l1"), ".3f")
    if stage != "train_pi" or budget not in study.budget_list():
        return "—"
    return _fmt(_checkpoint_meta(study, "pi", budget).get("best_val_l1"), ".3f")
