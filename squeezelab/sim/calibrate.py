"""Calibration of the simulated rig against the paper's numbers (:mod:`squeezelab.paper`).

:func:`run_calibration` collects, on the simulated rig, a PI set like the
paper's (42 trials from 5 bottles) and constant-speed trials at 0.6, 1.1 and
1.25 mm/s from the start, then measures what the paper reports.
:func:`calibration_table` prints paper value beside simulator value.
"""

from __future__ import annotations

import asyncio
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from squeezelab import paper
from squeezelab.agents.registry import make_agent
from squeezelab.config import Config
from squeezelab.episodes import COMMAND_WIDTH, list_episodes, read_episode
from squeezelab.metrics import DISCARD_S, scale_fit, sigma
from squeezelab.session import run_collection

CONSTANT_SPEEDS = paper.CONSTANT_SPEEDS_MM_S


@dataclass
class TrialFigures:
    sigma: float
    flow: float
    rmse: float
    speed: float       # mean closing speed over the scored window, mm/s
    duration: float
    stop: str
    complete: bool


@dataclass
class CalibrationReport:
    pi: list[TrialFigures]
    constant: dict[float, list[TrialFigures]] = field(default_factory=dict)
    trials_per_bottle: float = math.nan
    sim_seconds: float = 0.0


def trial_figures(path: Path) -> TrialFigures:
    ep = read_episode(path, extra=(COMMAND_WIDTH,))
    fit = scale_fit(ep.scale_time, ep.scale_weight)
    speed = math.nan
    if ep.qpos is not None:
        keep = ep.time >= DISCARD_S
        if keep.sum() > 3:
            speed = -float(np.polyfit(ep.time[keep], ep.qpos[keep, 0], 1)[0])
    return TrialFigures(
        sigma=sigma(ep.time, ep.pressure), flow=fit.slope, rmse=fit.rmse, speed=speed,
        duration=float(ep.time[-1]) if len(ep.time) else 0.0, stop=ep.stop_reason, complete=ep.complete,
    )


def _collect(cfg: Config, agent_name: str, out: Path, trials: int | None, bottles: int | None,
             console: Console | None, **kw) -> float:
    agent = make_agent(agent_name, cfg, **kw)
    outcome = asyncio.run(run_collection(cfg, agent, out, trials=trials, bottles=bottles, console=console,
                                         live=console is not None))
    return outcome.sim_seconds


def run_calibration(cfg: Config, trials: int = paper.DATASETS[paper.PI].n, bottles: int = paper.TRAIN_BOTTLES,
                    out: Path | None = None,
                    console: Console | None = None, constant_trials: int = 3) -> CalibrationReport:
    """Collect and measure.  The trials go to ``out`` (a temporary folder when None), which should be
    new or empty: every trial file found there is measured (``sim calibrate --out`` hands it a fresh
    folder that is published at the end, :func:`squeezelab.outputs.publish_folder`)."""
    with tempfile.TemporaryDirectory(prefix="squeezelab-calibrate-") as tmp:
        root = Path(out) if out is not None else Path(tmp)
        pi_dir = root / "pi"
        sim_s = _collect(cfg, "pi", pi_dir, trials, bottles, console)
        pi = [trial_figures(p) for p in list_episodes(pi_dir)]
        report = CalibrationReport(pi=pi, sim_seconds=sim_s)
        bottles_used = {read_episode(p).attrs.get("bottle") for p in list_episodes(pi_dir)}
        report.trials_per_bottle = len(pi) / max(1, len(bottles_used))
        for v in CONSTANT_SPEEDS:
            d = root / f"constant_{v:g}"
            report.sim_seconds += _collect(cfg, "constant", d, constant_trials, None, console, speed=v)
            report.constant[v] = [trial_figures(p) for p in list_episodes(d)]
    return report


def _ms(xs: list[float]) -> str:
    a = np.array([x for x in xs if math.isfinite(x)])
    if not len(a):
        return "—"
    return f"{a.mean():.2f} ± {a.std(ddof=1) if len(a) > 1 else 0:.2f}"


def _med(xs: list[float], fmt: str = ".2f") -> str:
    a = np.array([x for x in xs if math.isfinite(x)])
    return "—" if not len(a) else f"{np.median(a):{fmt}}"


def calibration_table(r: CalibrationReport) -> Table:
    done = [t for t in r.pi if t.complete]
    t = Table(title="simulated rig vs the paper")
    t.add_column("quantity")
    t.add_column("paper", justify="right")
    t.add_column("simulator", justify="right")
    pi = paper.DATASETS[paper.PI]
    t.add_row("PI trials / complete", f"{pi.n} from {paper.TRAIN_BOTTLES} bottles",
              f"{len(r.pi)} / {len(done)} ({r.trials_per_bottle:.1f} per bottle)")
    t.add_row("PI σ, mean ± sd (Pa)", f"{pi.mean:.0f} ± {pi.sd:.0f}", _ms([x.sigma for x in done]))
    t.add_row("PI σ, typical (median) trial (Pa)", f"{paper.PI_TYPICAL_SIGMA_PA:.0f}", _med([x.sigma for x in done], ".1f"))
    t.add_row("PI flow rate, median (g/s)", f"{paper.PI_FLOW_G_S:.2f}", _med([x.flow for x in done]))
    t.add_row("PI flow rate, range (g/s)", "—",
              f"{min(x.flow for x in done):.2f} .. {max(x.flow for x in done):.2f}" if done else "—")
    t.add_row("PI scale linear-fit RMSE, median (g)", f"{paper.PI_FIT_RMSE_G:.2f}", _med([x.rmse for x in done]))
    t.add_row("PI closing speed, median (mm/s)", f"≈ {paper.PI_CLOSING_SPEED_MM_S:g}", _med([x.speed for x in done]))
    t.add_row("PI trial duration, median (s)", f"≈ {paper.PI_TRIAL_DURATION_S:.0f}",
              _med([x.duration for x in done], ".1f"))
    pi_rmse = np.median([x.rmse for x in done]) if done else math.nan
    for v, trials in r.constant.items():
        theirs = (f"{paper.CONSTANT_FIT_RMSE_G:.2f} (> {paper.CONSTANT_RMSE_RATIO:.0f}x PI)"
                  if v == paper.CONSTANT_SPEEDS_MM_S[0] else "similar drift")
        rm = [x.rmse for x in trials]
        ratio = np.median(rm) / pi_rmse if math.isfinite(pi_rmse) and pi_rmse > 0 else math.nan
        t.add_row(f"constant {v:g} mm/s: fit RMSE, median (g)", theirs, f"{_med(rm)} ({ratio:.0f}x PI)")
        t.add_row(f"constant {v:g} mm/s: σ, median (Pa)", "drifts", _med([x.sigma for x in trials], ".0f"))
    return t
