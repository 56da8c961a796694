"""``squeezelab score`` and ``squeezelab plot``: the paper's evaluation of collected trials.

``score`` reads trial files (read-only; only attributes, time, pressure and
scale), prints per-trial scores, per-group summaries, pairwise comparisons and
the beats-best shares as tables (or, with ``--json``, the same content as JSON
on stdout and nothing else there), and optionally draws the paper's histograms.
Bad files are listed with their path and reason and left out; the command fails
(exit 1) only when nothing at all could be scored or a requested plot was not
drawn.  A trial whose pressure series holds NaN (or infinite) samples is scored
over its finite ones, with a note naming the trial and the count.  ``plot`` draws
one trial.

A figure (``score --plot``, ``plot --out``) is one whole artefact
(:mod:`squeezelab.outputs`): locked while the command runs, drawn under a temporary
name beside its final one and published whole; an existing file is replaced only
with ``--overwrite``; a figure over, inside or around an input is refused (exit 2);
a full disk or a read-only folder is one line naming the file (exit 1).
The computations live in :mod:`squeezelab.scoring`, the figures in
:mod:`squeezelab.plots`; docs/scoring.md explains every number.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape
from rich.table import Table

from squeezelab.cli import app, console, err_console
from squeezelab.metrics import DISCARD_S
from squeezelab.scoring import (
    BOOTSTRAP_REPS, BOOTSTRAP_SEED, LEFT_OUT_REASONS, ScoreReport, score_paths,
)


def _f(x: float | None, fmt: str = ".1f", unit: str = "") -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:{fmt}}{unit}"


def _pct(x: float | None) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{100 * x:.1f} %"


def _check_discard(value: float) -> float:
    if not math.isfinite(value) or value < 0:
        raise typer.BadParameter("must be a finite number of seconds >= 0", param_hint="--discard")
    return value


def _trials_table(report: ScoreReport) -> Table:
    t = Table(title=f"Trials scored ({len(report.trials)})", title_justify="left")
    for name, just in (("group", "left"), ("trial file", "left"), ("σ Pa", "right"), ("flow g/s", "right"),
                       ("fit RMSE g", "right"), ("duration s", "right"), ("stop", "left")):
        t.add_column(name, justify=just)
    for s in report.trials:
        t.add_row(escape(s.group(report.by)), escape(s.path), _f(s.sigma_pa), _f(s.flow_g_s, ".2f"), _f(s.rmse_g, ".2f"),
                  _f(s.duration_s, ".1f"), escape(s.stop_reason))
    return t


def _groups_table(report: ScoreReport) -> Table:
    t = Table(title=f"Groups (by {report.by}; σ over t ≥ {report.discard_s:g} s)", title_justify="left")
    for name, just in (("group", "left"), ("n", "right"), ("σ mean ± sd Pa", "right"), ("min", "right"),
                       ("median", "right"), ("max", "right"), ("left out", "left")):
        t.add_column(name, justify=just)
    for g in report.groups:
        left = ", ".join(f"{v} {k}" for k, v in g.left_out.items() if v) or "none"
        mean_sd = "—" if g.n == 0 else f"{_f(g.mean)} ± {_f(g.sd)}"
        t.add_row(escape(g.key), str(g.n), mean_sd, _f(g.min), _f(g.median), _f(g.max), left)
        if g.paper is not None:
            p = g.paper
            ms = f"{p.mean:.0f} ± {p.sd:.0f}" if p.mean is not None and p.sd is not None else "—"
            t.add_row(f"  [dim]paper {p.label}[/]", f"[dim]{p.n}[/]", f"[dim]{ms}[/]",
                      f"[dim]{_f(p.best, '.0f')}[/]", "", "", "", style="dim")
    return t


def _pairs_table(report: ScoreReport) -> Table:
    b = report.bootstrap
    t = Table(title="P[A scores better (lower σ) than B]", title_justify="left",
              caption=f"Gaussian: Φ((μB − μA)/√(sA² + sB²)), the paper's assumption.  Empirical: Mann–Whitney AUC, "
                      f"{b.get('reps')} bootstrap resamples (seed {b.get('seed')}), percentile 95 % interval.",
              caption_justify="left")
    cols = ["A", "B", "Gaussian", "empirical (AUC)", "95 % interval"]
    if report.reference:
        cols.append("paper")
    for c in cols:
        t.add_column(c, justify="left" if c in ("A", "B") else "right")
    for p in report.pairs:
        row = [escape(p.a), escape(p.b), _pct(p.gaussian_p), _pct(p.auc), f"{_pct(p.auc_lo)} – {_pct(p.auc_hi)}"]
        if report.reference:
            row.append(_pct(p.paper_p))
        t.add_row(*row)
    return t


def _beats_table(report: ScoreReport) -> Table:
    t = Table(title="Share of a group's trials that beat another group's best σ", title_justify="left")
    cols = ["group", "beats best of", "that best Pa", "share"]
    if report.reference:
        cols.append("paper")
    for c in cols:
        t.add_column(c, justify="right" if c in ("that best Pa", "share", "paper") else "left")
    for b in report.beats_best:
        row = [escape(b.group), escape(b.other), _f(b.other_best), f"{_pct(b.share)} ({b.count}/{b.n})"]
        if report.reference:
            row.append(_pct(b.paper_share))
        t.add_row(*row)
    return t


def _print_report(report: ScoreReport, brief: bool) -> None:
    if report.trials and not brief:
        console.print(_trials_table(report))
    if report.groups:
        console.print(_groups_table(report))
    if report.pairs:
        console.print(_pairs_table(report))
    if report.beats_best:
        console.print(_beats_table(report))
    if report.left_out:
        counts = {r: sum(1 for x in report.left_out if x.reason == r) for r in LEFT_OUT_REASONS}
        head = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
        console.print(f"[yellow]Left out: {len(report.left_out)} trial file(s) ({head})[/]", highlight=False)
        for x in report.left_out:
            console.print(f"  {x.path}: {x.reason}: {x.detail}", highlight=False, markup=False, soft_wrap=True)
    for p in report.problems:
        console.print(f"input {p.path}: {p.reason}", style="yellow", highlight=False, markup=False, soft_wrap=True)
    _print_notes(report, console)


def _print_notes(report: ScoreReport, where) -> None:
    """The trials scored with something to say about them (NaN pressure samples left out of σ)."""
    for line in report.notes():
        where.print(f"note: {line}", style="yellow", highlight=False, markup=False, soft_wrap=True)


def _figure_format(path: Path, flag: str) -> str:
    from squeezelab.plots import figure_format

    try:
        return figure_format(path)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint=flag) from None


@app.command()
def score(
    dirs: list[Path] = typer.Argument(..., metavar="DIR...", help="dataset folders (or single trial files)",
                                      show_default=False),
    as_json: bool = typer.Option(False, "--json", help="write the results as JSON to stdout (nothing else there)"),
    plot: Optional[Path] = typer.Option(None, "--plot", metavar="FILE.png",
                                        help="draw the paper's histograms to FILE.png (format by suffix; not an existing "
                                             "file without --overwrite, not inside an input)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing --plot file"),
    discard: float = typer.Option(DISCARD_S, "--discard", metavar="S", help="seconds of /time left out of every score",
                                  callback=_check_discard),
    by: str = typer.Option("agent", "--by", help="group trials by agent or by dataset folder"),
    reference: Optional[str] = typer.Option(None, "--reference", metavar="paper",
                                            help="show the paper's figures beside the matching groups"),
    brief: bool = typer.Option(False, "--brief", help="leave the per-trial table out"),
    bootstrap: int = typer.Option(BOOTSTRAP_REPS, "--bootstrap", min=100, help="bootstrap resamples for the AUC interval"),
    seed: int = typer.Option(BOOTSTRAP_SEED, "--seed", help="bootstrap seed (same seed, same interval)"),
) -> None:
    """Score trials as the paper does: σ of the pressure after the first 2 s, per trial, per group, and
    P[A better than B] for every pair of groups."""
    if by not in ("agent", "dataset"):
        raise typer.BadParameter("choose agent or dataset", param_hint="--by")
    if reference not in (None, "paper"):
        raise typer.BadParameter("the only reference is 'paper'", param_hint="--reference")
    from squeezelab.outputs import check_not_input, publish_file, write_error

    if plot is not None:
        check_not_input(plot, dirs, "--plot")       # first: "over a trial file" says more than its suffix
    fmt = _figure_format(plot, "--plot") if plot is not None else None
    # The figure's output is taken (locked, checked) before anything is scored, and held to the end.
    target = (publish_file(plot, overwrite=overwrite, inputs=dirs, flag="--plot") if plot is not None
              else contextlib.nullcontext(None))
    with target as tmp:
        report = score_paths(dirs, discard=discard, by=by, reference=reference,  # type: ignore[arg-type]
                             reps=bootstrap, seed=seed)
        if as_json:
            sys.stdout.write(json.dumps(report.to_dict(), indent=1, allow_nan=False) + "\n")
            sys.stdout.flush()
            _print_notes(report, err_console)
        else:
            _print_report(report, brief)
        if not report.trials:
            n = len(report.left_out)
            err_console.print(f"[red]nothing could be scored[/] ({n} trial file(s) left out, "
                              f"{len(report.problems)} input problem(s))", highlight=False)
            raise typer.Exit(1)
        if tmp is not None:
            from squeezelab.plots import PlotsUnavailable, score_histograms

            try:
                score_histograms(report, tmp, fmt=fmt)
            except PlotsUnavailable as e:
                # the table is printed; the figure that was asked for is not there: say so in the exit code
                err_console.print(f"[red]--plot not drawn:[/] {escape(str(e))}", highlight=False)
                raise typer.Exit(1)
            except OSError as e:
                raise write_error(plot, e) from None
    if plot is not None:
        (err_console if as_json else console).print(f"wrote {plot}", highlight=False, markup=False, soft_wrap=True)


@app.command("plot")
def plot_trial(
    trial: Path = typer.Argument(..., metavar="TRIAL.h5", help="one trial file", show_default=False),
    out: Optional[Path] = typer.Option(None, "--out", "-o", metavar="FILE.png",
                                       help="where to write the figure (default: ./<trial name>.png; format by "
                                            "suffix; not an existing file without --overwrite)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing --out file"),
    discard: float = typer.Option(DISCARD_S, "--discard", metavar="S", help="seconds of /time shaded and left out",
                                  callback=_check_discard),
) -> None:
    """Draw one trial: pressure, gripper opening and scale weight against time, with σ and the scale's fit."""
    from squeezelab.outputs import check_not_input
    from squeezelab.plots import PlotsUnavailable, publish_figure, trial_figure

    target = out if out is not None else Path.cwd() / (trial.stem + ".png")
    check_not_input(target, [trial])
    _figure_format(target, "--out")
    try:
        written = publish_figure(lambda tmp, fmt: trial_figure(trial, tmp, discard, fmt=fmt), target,
                                 overwrite=overwrite, inputs=[trial])
    except PlotsUnavailable as e:
        err_console.print(str(e), style="red", markup=False, highlight=False)
        raise typer.Exit(1)
    console.print(f"wrote {written}", highlight=False, markup=False, soft_wrap=True)
