"""Why a policy scores differently from its demonstrations: measures of the rollouts themselves.

(Over 400 lines: the metrics, their grouping, the report's sentences and the figure belong
together -- each sentence is a comparison of metrics defined here, and the tests check them as
one unit.)

``squeezelab reproduce`` scores each dataset by σ (:func:`squeezelab.scoring.score_trial`).  σ
says *how much* the pressure moved, not *why*.  This module reads the same trial files (through
:mod:`squeezelab.episodes`) and measures, per dataset and per start class, how the agent starts a
trial and how it moves the gripper, so that the report can say where a σ difference comes from.

Reference pressure
    The trial's ``setpoint`` attribute when it is finite (the PI teacher); otherwise (the
    teleoperator, the ACT policies, which have none) ``P_rest`` + the PI teacher's setpoint
    offset from the trial's own config (``agents.pi.setpoint_offset_pa``, the paper's 1.2 kPa when
    the config does not say).  The error is ``e = P − reference`` (Pa).

Start class (:func:`start_class`)
    ``"high"`` when the start pressure is above the reference, else ``"low"``.  The start pressure
    is ``P_init`` when the protocol squeezed to it; an agent that starts from rest (``P_init`` =
    ``P_rest``: the teleoperator makes its own start, from zero flow or from a high flow) is
    classified by the highest pressure of its first ``discard_s`` seconds of regulation, and its
    start is the time of that peak (else regulation start, ``/time`` 0).  The reach, settle and
    overshoot measures below look only at or after the start.

Per trial (:class:`TrialMetrics`), over the regulation steps (``/phase`` = regulate, ``/time`` ≥ 0)
    * ``sigma_pa``: σ from :func:`squeezelab.scoring.score_trial` (same window, same rules);
    * ``transient_share``: the part of σ² that comes from the *start transient*, the first
      ``transient_s`` seconds after the discard window: Σ over those samples of (P − mean)² divided
      by Σ over the whole window (mean: the window's mean, as σ), so that σ² = σ²·share + σ²·(1 − share);
    * ``reach_s``: time from regulation start until ``|e| ≤ band_pa`` first, at or after the
      start (NaN: never);
    * ``overshoot_pa``: after the pressure first crosses the reference (from below for a low
      start, from above for a high one), the largest excursion past it within :data:`OVERSHOOT_S`
      seconds (NaN: never crossed);
    * ``settle_own_s`` / ``overshoot_own_pa``: the same two, measured against the trial's *own*
      level (the median pressure after the start transient) instead of the reference -- what σ
      sees, since σ is the spread around the trial's own mean;
    * ``bias_pa``: the mean of ``e`` after the discard window;
    * actions, after the discard window (the scored part): ``closing_mm_s`` (the mean closing
      speed, −mean move / step), ``move_sd_mm`` (sd of the applied relative move ``/action``), ``dmove_rms_mm`` (RMS of the step-to-step change of the move: how
      jittery), ``move_ac1`` (lag-1 autocorrelation of the move), and a proportional response:
      the least-squares line ``move = a + b·e`` with ``slope_mm_kpa`` = b (mm per kPa) and ``r2``
      the fraction of the move's variance it explains;
    * ``at_w_min``: fraction of those steps with the opening within ``W_MIN_TOL_MM`` of W_min;
      ``at_step_limit``: fraction whose move is at the per-step safety limit
      (``safety.max_step_mm``), i.e. the gripper's speed stop.

Per group (:class:`GroupMetrics`, dataset × start class, plus ``"all"``): the mean of each trial
measure over the trials where it is defined (the reach and settle times: the median), and how
many trials reached the band.  Files that cannot be used are counted per reason, never raised.

:func:`rollout_section` writes the report's markdown section from these numbers (every claim an
explicit comparison of measured values); :func:`rollout_figure` draws the mean traces.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from squeezelab import paper
from squeezelab.episodes import PHASE_REGULATE, EpisodeError, list_episodes, read_episode
from squeezelab.scoring import PARTIAL_GLOB, TrialScore, auc_better, bootstrap_auc, score_trial

#: Band around the reference for the time to reach it (Pa).
BAND_PA = 50.0
#: The start transient: this many seconds after the discard window (s).
TRANSIENT_S = 3.0
#: How long after the first crossing an overshoot is looked for (s).
OVERSHOOT_S = 3.0
#: An opening this close to W_min counts as at W_min (mm).
W_MIN_TOL_MM = 0.5
#: A move this close to the per-step limit counts as at the limit (mm).
STEP_LIMIT_TOL_MM = 1e-3
#: Two slopes within this factor of each other count as the same average response.
SIMILAR_FACTOR = 1.5
#: The mean traces: time since regulation start, 0 .. TRACE_S at the control rate.
TRACE_S = 20.0
TRACE_DT = 1.0 / paper.CONTROL_HZ

START_CLASSES = ("low", "high")
ALL = "all"
#: The datasets the section knows, in its order, with the paper's names.
DATASET_LABELS: dict[str, str] = {
    "pi": paper.DATASETS[paper.PI].label,
    "teleop": paper.DATASETS[paper.TELEOP].label,
    "eval_pi": paper.DATASETS[paper.ACT_PI].label,
    "eval_teleop": paper.DATASETS[paper.ACT_TELEOP].label,
}
SKIP_REASONS = ("incomplete", "too short", "unreadable", "no actions")
HEADING = "## Why Π_Teleop scores better than its demonstrations"

_ATTRS = ("p_rest", "p_init", "setpoint", "config", "stop_reason")


# ---------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------


@dataclass
class TrialMetrics:
    """The measures of one trial (see the module docstring)."""

    path: str
    dataset: str
    start: str
    start_error_pa: float        # start pressure − reference
    reference_pa: float
    sigma_pa: float
    transient_share: float
    transient_time_share: float  # the start transient's share of the scored window's samples
    reach_s: float
    overshoot_pa: float
    settle_own_s: float
    overshoot_own_pa: float
    bias_pa: float
    closing_mm_s: float
    move_sd_mm: float
    dmove_rms_mm: float
    move_ac1: float
    slope_mm_kpa: float
    r2: float
    at_w_min: float
    at_step_limit: float
    error_trace: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    move_trace: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    @property
    def variance(self) -> float:
        return self.sigma_pa ** 2


@dataclass
class GroupMetrics:
    """One dataset's trials of one start class (or ``"all"``): means of the trial measures."""

    dataset: str
    start: str
    n: int
    sigma_pa: float = math.nan
    variance: float = math.nan           # mean σ² (Pa²)
    transient_variance: float = math.nan  # mean σ² from the start transient (Pa²)
    transient_time_share: float = math.nan  # mean share of the scored samples in the start transient
    reach_s: float = math.nan            # median over trials that reached the band
    reached: int = 0
    overshoot_pa: float = math.nan
    settle_own_s: float = math.nan       # median over trials that settled
    settled_own: int = 0
    overshoot_own_pa: float = math.nan
    bias_pa: float = math.nan
    closing_mm_s: float = math.nan
    move_sd_mm: float = math.nan
    dmove_rms_mm: float = math.nan
    move_ac1: float = math.nan
    slope_mm_kpa: float = math.nan
    r2: float = math.nan
    at_w_min: float = math.nan
    at_step_limit: float = math.nan

    @property
    def steady_variance(self) -> float:
        return self.variance - self.transient_variance


@dataclass
class RolloutAnalysis:
    """Every trial's measures, the groups, what was skipped and the settings used."""

    discard_s: float
    band_pa: float
    transient_s: float
    datasets: list[str]                       # in table order
    given: dict[str, bool]                    # dataset -> a folder with trial files was given
    trials: list[TrialMetrics]
    skipped: dict[str, dict[str, int]]        # dataset -> reason -> count
    groups: list[GroupMetrics]
    grid: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    def group(self, dataset: str, start: str = ALL) -> GroupMetrics | None:
        for g in self.groups:
            if g.dataset == dataset and g.start == start:
                return g
        return None

    def trials_of(self, dataset: str, start: str = ALL) -> list[TrialMetrics]:
        return [t for t in self.trials if t.dataset == dataset and start in (ALL, t.start)]


# ---------------------------------------------------------------------------
# One trial
# ---------------------------------------------------------------------------


def _float(v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def _config(attrs: Mapping[str, Any]) -> dict[str, Any]:
    try:
        cfg = json.loads(attrs.get("config") or "{}")
    except (TypeError, ValueError):
        return {}
    return cfg if isinstance(cfg, dict) else {}


def _config_value(cfg: Mapping[str, Any], keys: Sequence[str], default: float) -> float:
    node: Any = cfg
    for k in keys:
        if not isinstance(node, Mapping) or k not in node:
            return default
        node = node[k]
    x = _float(node)
    return x if math.isfinite(x) else default


def reference_pressure(attrs: Mapping[str, Any]) -> float:
    """The trial's setpoint, or P_rest + the PI teacher's setpoint offset when it has none (Pa)."""
    sp = _float(attrs.get("setpoint"))
    if math.isfinite(sp):
        return sp
    offset = _config_value(_config(attrs), ("agents", "pi", "setpoint_offset_pa"), paper.SETPOINT_OFFSET_PA)
    return _float(attrs.get("p_rest")) + offset


def start_class(attrs: Mapping[str, Any], t: np.ndarray, p: np.ndarray, reference: float,
                discard_s: float) -> tuple[str, float, float]:
    """``("low" | "high", start pressure − reference, time of the start)``: the module docstring's rule.

    The start is regulation start (``/time`` 0) when the protocol squeezed to P_init, else the time
    of the rest-start agent's early peak."""
    p_init, p_rest = _float(attrs.get("p_init")), _float(attrs.get("p_rest"))
    if math.isfinite(p_init) and p_init != p_rest:
        start, t_start = p_init, 0.0
    else:
        early = np.flatnonzero((t >= 0) & (t < discard_s) & np.isfinite(p))
        if not len(early):
            return "low", math.nan, 0.0
        k = early[int(np.argmax(p[early]))]
        start, t_start = float(p[k]), float(t[k])
    err = start - reference
    return ("high" if err > 0 else "low"), err, t_start


def first_time_within(t: np.ndarray, e: np.ndarray, band: float, after_s: float = 0.0) -> float:
    """The first time at or after ``after_s`` that ``|e| ≤ band`` (NaN: never)."""
    hit = np.flatnonzero((np.abs(e) <= band) & (t >= after_s))
    return float(t[hit[0]]) if len(hit) else math.nan


def overshoot(t: np.ndarray, e: np.ndarray, from_below: bool, window_s: float, after_s: float = 0.0) -> float:
    """Largest excursion past zero within ``window_s`` after ``e`` first crosses it at or after
    ``after_s``, coming from below (``from_below``) or from above (NaN: never crossed)."""
    past = e if from_below else -e
    cross = np.flatnonzero((past >= 0) & (t >= after_s))
    if not len(cross):
        return math.nan
    t_cross = t[cross[0]]
    near = (t >= t_cross) & (t <= t_cross + window_s)
    return float(max(0.0, np.max(past[near])))


def move_statistics(u: np.ndarray) -> tuple[float, float, float]:
    """(sd, RMS of the step-to-step change, lag-1 autocorrelation) of the moves."""
    if len(u) < 3:
        return math.nan, math.nan, math.nan
    sd = float(np.std(u))
    d = np.diff(u)
    dms = float(np.sqrt(np.mean(d * d)))
    a, b = u[:-1] - u[:-1].mean(), u[1:] - u[1:].mean()
    den = math.sqrt(float(np.sum(a * a) * np.sum(b * b)))
    ac1 = float(np.sum(a * b) / den) if den > 0 else math.nan
    return sd, dms, ac1


def closing_speed(t: np.ndarray, u: np.ndarray) -> float:
    """The mean closing speed (mm/s, positive closes): −mean move / the median step."""
    if len(u) < 2:
        return math.nan
    dt = float(np.median(np.diff(t)))
    return -float(np.mean(u)) / dt if dt > 0 else math.nan


def proportional_fit(e_kpa: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    """Least-squares ``u = a + b·e``: (b in mm/kPa, R²); NaN when undefined."""
    if len(u) < 3:
        return math.nan, math.nan
    ec, uc = e_kpa - e_kpa.mean(), u - u.mean()
    see, suu = float(np.sum(ec * ec)), float(np.sum(uc * uc))
    if see == 0.0:
        return math.nan, math.nan
    b = float(np.sum(ec * uc)) / see
    if suu == 0.0:
        return b, math.nan
    resid = uc - b * ec
    return b, 1.0 - float(np.sum(resid * resid)) / suu


def transient_time_share(t: np.ndarray, p: np.ndarray, discard_s: float, transient_s: float) -> float:
    """The share of the scored samples that lie in [discard, discard + transient)."""
    w = (t >= discard_s) & np.isfinite(p)
    return float(np.mean(t[w] < discard_s + transient_s)) if w.any() else math.nan


def transient_share(t: np.ndarray, p: np.ndarray, discard_s: float, transient_s: float) -> float:
    """The part of σ² from the samples in [discard, discard + transient) (the window's mean as σ's)."""
    w = (t >= discard_s) & np.isfinite(p)
    if w.sum() < 2:
        return math.nan
    dev = p[w] - p[w].mean()
    total = float(np.sum(dev * dev))
    if total == 0.0:
        return 0.0
    early = t[w] < discard_s + transient_s
    return float(np.sum(dev[early] ** 2)) / total


def on_grid(t: np.ndarray, x: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """``x`` interpolated on ``grid``; NaN outside the trial."""
    ok = np.isfinite(x)
    out = np.full(len(grid), np.nan)
    if ok.sum() < 2:
        return out
    tt, xx = t[ok], x[ok]
    inside = (grid >= tt[0]) & (grid <= tt[-1])
    out[inside] = np.interp(grid[inside], tt, xx)
    return out


def _regulation(ep: Any) -> np.ndarray:
    keep = ep.time >= 0.0
    if ep.phase is not None and len(ep.phase) == len(ep.time):
        keep &= ep.phase == PHASE_REGULATE
    return keep


def _own_level(t: np.ndarray, p: np.ndarray, after_s: float, discard_s: float) -> float:
    late = (t >= after_s) & np.isfinite(p)
    if late.sum() < 2:
        late = (t >= discard_s) & np.isfinite(p)
    return float(np.median(p[late])) if late.any() else math.nan


def _fraction(mask: np.ndarray) -> float:
    return float(np.mean(mask)) if len(mask) else math.nan


def measure_trial(path: Path, dataset: str, score: TrialScore, grid: np.ndarray, *, discard_s: float,
                  band_pa: float, transient_s: float) -> TrialMetrics | str:
    """The measures of one scored trial, or the reason it cannot be measured."""
    try:
        ep = read_episode(path, attrs=_ATTRS)
    except EpisodeError:
        return "unreadable"
    if ep.action is None or ep.qpos is None:
        return "no actions"
    keep = _regulation(ep)
    t, p = ep.time[keep], ep.pressure[keep]
    u = ep.action[keep, 0].astype(np.float64)
    width = ep.qpos[keep, 0].astype(np.float64)
    ref = reference_pressure(ep.attrs)
    if not math.isfinite(ref) or len(t) < 3:
        return "unreadable"
    e = p - ref
    cls, start_err, t0 = start_class(ep.attrs, t, p, ref, discard_s)
    level = _own_level(t, p, discard_s + transient_s, discard_s)
    own = p - level
    scored = (t >= discard_s) & np.isfinite(p) & np.isfinite(u)
    e_s, u_s = e[scored], u[scored]
    sd, dms, ac1 = move_statistics(u_s)
    slope, r2 = proportional_fit(e_s / 1000.0, u_s)
    cfg = _config(ep.attrs)
    w_min = _config_value(cfg, ("safety", "w_min_mm"), paper.W_MIN_MM)
    max_step = _config_value(cfg, ("safety", "max_step_mm"), math.nan)
    at_limit = _fraction(np.abs(u_s) >= max_step - STEP_LIMIT_TOL_MM) if math.isfinite(max_step) else math.nan
    own_at_start = float(np.interp(t0, t[np.isfinite(own)], own[np.isfinite(own)])) if np.isfinite(own).any() \
        else math.nan
    return TrialMetrics(
        path=str(path), dataset=dataset, start=cls, start_error_pa=start_err, reference_pa=ref,
        sigma_pa=score.sigma_pa, transient_share=transient_share(t, p, discard_s, transient_s),
        transient_time_share=transient_time_share(t, p, discard_s, transient_s),
        reach_s=first_time_within(t, e, band_pa, t0),
        overshoot_pa=overshoot(t, e, cls == "low", OVERSHOOT_S, t0),
        settle_own_s=first_time_within(t, own, band_pa, t0),
        overshoot_own_pa=overshoot(t, own, own_at_start < 0, OVERSHOOT_S, t0),
        bias_pa=float(np.mean(e_s)) if len(e_s) else math.nan,
        closing_mm_s=closing_speed(t[scored], u_s), move_sd_mm=sd, dmove_rms_mm=dms, move_ac1=ac1,
        slope_mm_kpa=slope, r2=r2,
        at_w_min=_fraction(width[scored] <= w_min + W_MIN_TOL_MM), at_step_limit=at_limit,
        error_trace=on_grid(t, e, grid), move_trace=on_grid(t, u, grid),
    )


# ---------------------------------------------------------------------------
# Groups
# ---------------------------------------------------------------------------


def _mean(values: Iterable[float]) -> float:
    v = np.array([x for x in values if math.isfinite(x)], dtype=np.float64)
    return float(np.mean(v)) if len(v) else math.nan


def _median_defined(values: Iterable[float]) -> tuple[float, int]:
    v = np.array([x for x in values if math.isfinite(x)], dtype=np.float64)
    return (float(np.median(v)) if len(v) else math.nan), len(v)


_MEANS = ("sigma_pa", "transient_time_share", "overshoot_pa", "overshoot_own_pa", "bias_pa", "closing_mm_s",
          "move_sd_mm",
          "dmove_rms_mm", "move_ac1", "slope_mm_kpa", "r2", "at_w_min", "at_step_limit")


def summarise_group(dataset: str, start: str, trials: Sequence[TrialMetrics]) -> GroupMetrics:
    """Means (medians for the times) of the trial measures of one group."""
    g = GroupMetrics(dataset=dataset, start=start, n=len(trials))
    if not trials:
        return g
    for name in _MEANS:
        setattr(g, name, _mean(getattr(t, name) for t in trials))
    g.variance = _mean(t.variance for t in trials)
    g.transient_variance = _mean(t.variance * t.transient_share for t in trials)
    g.reach_s, g.reached = _median_defined(t.reach_s for t in trials)
    g.settle_own_s, g.settled_own = _median_defined(t.settle_own_s for t in trials)
    return g


def _dataset_order(keys: Iterable[str]) -> list[str]:
    keys = list(keys)
    return list(DATASET_LABELS) + [k for k in keys if k not in DATASET_LABELS]


def _analyse_folder(dataset: str, folder: Path | None, grid: np.ndarray, skipped: dict[str, int], *,
                    discard_s: float, band_pa: float, transient_s: float) -> tuple[list[TrialMetrics], bool]:
    if folder is None or not Path(folder).is_dir():
        return [], False
    folder = Path(folder)
    skipped["incomplete"] += len(list(folder.glob(PARTIAL_GLOB)))
    files = list_episodes(folder)
    out: list[TrialMetrics] = []
    for path in files:
        score = score_trial(path, discard_s, dataset)
        if not isinstance(score, TrialScore):
            skipped[score.reason] = skipped.get(score.reason, 0) + 1
            continue
        try:
            m = measure_trial(path, dataset, score, grid, discard_s=discard_s, band_pa=band_pa,
                              transient_s=transient_s)
        except Exception:  # noqa: BLE001 - a bad file is counted, never fatal
            m = "unreadable"
        if isinstance(m, str):
            skipped[m] = skipped.get(m, 0) + 1
        else:
            out.append(m)
    return out, bool(files)


def analyse_rollouts(folders: Mapping[str, Path], discard_s: float = paper.DISCARD_S, *,
                     band_pa: float = BAND_PA, transient_s: float = TRANSIENT_S) -> RolloutAnalysis:
    """Measure every trial of each dataset folder (keys: ``pi``, ``teleop``, ``eval_pi``,
    ``eval_teleop``, any other key after them) and summarise per dataset and start class.
    A missing key, a missing or empty folder gives groups with no trials."""
    grid = np.arange(int(round(TRACE_S / TRACE_DT)) + 1) * TRACE_DT
    datasets = _dataset_order(folders)
    trials: list[TrialMetrics] = []
    skipped: dict[str, dict[str, int]] = {}
    given: dict[str, bool] = {}
    for ds in datasets:
        skipped[ds] = {r: 0 for r in SKIP_REASONS}
        found, given[ds] = _analyse_folder(ds, folders.get(ds), grid, skipped[ds], discard_s=discard_s,
                                           band_pa=band_pa, transient_s=transient_s)
        trials.extend(found)
    groups = [summarise_group(ds, start, [t for t in trials if t.dataset == ds and start in (ALL, t.start)])
              for ds in datasets for start in (*START_CLASSES, ALL)]
    return RolloutAnalysis(discard_s=discard_s, band_pa=band_pa, transient_s=transient_s, datasets=datasets,
                           given=given, trials=trials, skipped=skipped, groups=groups, grid=grid)


# ---------------------------------------------------------------------------
# The section
# ---------------------------------------------------------------------------


def label(dataset: str) -> str:
    return DATASET_LABELS.get(dataset, dataset)


def _fmt(x: float, digits: int = 0, pct: bool = False) -> str:
    if not math.isfinite(x):
        return "–"
    return f"{100 * x:.0f} %" if pct else f"{x:.{digits}f}"


_TABLE_START = (
    ("σ (Pa)", lambda g: _fmt(g.sigma_pa)),
    ("σ² from transient", lambda g: _fmt(g.transient_variance / g.variance, pct=True) if g.variance > 0 else "–"),
    ("reach band (s)", lambda g: f"{_fmt(g.reach_s, 1)} ({g.reached}/{g.n})"),
    ("overshoot (Pa)", lambda g: _fmt(g.overshoot_pa)),
    ("settle own (s)", lambda g: f"{_fmt(g.settle_own_s, 1)} ({g.settled_own}/{g.n})"),
    ("overshoot own (Pa)", lambda g: _fmt(g.overshoot_own_pa)),
    ("bias (Pa)", lambda g: _fmt(g.bias_pa)),
)
_TABLE_ACTION = (
    ("closing (mm/s)", lambda g: _fmt(g.closing_mm_s, 2)),
    ("move sd (mm)", lambda g: _fmt(g.move_sd_mm, 3)),
    ("Δmove RMS (mm)", lambda g: _fmt(g.dmove_rms_mm, 3)),
    ("lag-1 ac", lambda g: _fmt(g.move_ac1, 2)),
    ("slope (mm/kPa)", lambda g: _fmt(g.slope_mm_kpa, 3)),
    ("R²", lambda g: _fmt(g.r2, 2)),
    ("at W_min", lambda g: _fmt(g.at_w_min, pct=True)),
    ("at step limit", lambda g: _fmt(g.at_step_limit, pct=True)),
)


def _table(a: RolloutAnalysis, columns: Sequence[tuple[str, Callable[[GroupMetrics], str]]]) -> list[str]:
    head = ["dataset", "start", "n"] + [c for c, _ in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds in a.datasets:
        for start in (*START_CLASSES, ALL):
            g = a.group(ds, start)
            assert g is not None
            cells = [label(ds), start, str(g.n)]
            if g.n == 0:
                cells += ["no trials"] + [""] * (len(columns) - 1)
            else:
                cells += [f(g) for _, f in columns]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def _skipped_line(a: RolloutAnalysis) -> str:
    parts = []
    for ds in a.datasets:
        counts = {r: c for r, c in a.skipped.get(ds, {}).items() if c}
        if counts:
            parts.append(f"{label(ds)}: " + ", ".join(f"{c} {r}" for r, c in counts.items()))
        elif not a.given.get(ds):
            parts.append(f"{label(ds)}: no trial files")
    return ("Not analysed: " + "; ".join(parts) + ".") if parts else "Every trial file was analysed."


def _definitions(a: RolloutAnalysis) -> str:
    d, tr, band = a.discard_s, a.transient_s, a.band_pa
    return "\n\n".join([
        f"Definitions. *Reference*: the trial's setpoint, or P_rest + the PI teacher's offset "
        f"({paper.SETPOINT_OFFSET_PA:g} Pa by default) where the agent has none (teleop, ACT); e = P − reference. "
        f"*Start*: high when the start pressure is above the reference, else low; the start pressure is P_init, "
        f"or, for an agent that starts from rest (P_init = P_rest: the teleoperator), the highest pressure of "
        f"its first {d:g} s, and the measures below start at that peak. *σ*: as scored (population sd after "
        f"{d:g} s); *σ² from transient*: the share of "
        f"the group's mean σ² that comes from the samples in [{d:g}, {d + tr:g}) s, the start transient (deviations "
        f"from the whole window's mean, as σ). *Reach band*: median time from "
        f"regulation start until |e| ≤ {band:g} Pa (trials that reached it / all). *Overshoot*: the largest "
        f"excursion past the reference within {OVERSHOOT_S:g} s of the first crossing. *Settle own* / "
        f"*overshoot own*: the same against the trial's own level (median pressure after {d + tr:g} s). "
        f"*Bias*: mean e after {d:g} s.",
        f"Actions (steps after {d:g} s): the applied relative move u (mm per 1/{paper.CONTROL_HZ:g} s step); "
        f"*closing*: −mean u per second (positive closes); *move sd*; *Δmove RMS*: RMS of u[k] − u[k−1]; "
        f"*lag-1 ac*: autocorrelation of u at one step; "
        f"*slope*, *R²*: the least-squares line u = a + b·e (b in mm per kPa, R² the share of u's variance "
        f"it explains); *at W_min*: opening within {W_MIN_TOL_MM:g} mm of W_min; *at step limit*: |u| at "
        f"safety.max_step_mm. Each cell is the mean over the group's trials (times: the median).",
    ])


def _similar(x: float, y: float, factor: float = SIMILAR_FACTOR) -> bool:
    """Same sign and within ``factor`` of each other."""
    if not (math.isfinite(x) and math.isfinite(y)) or x * y <= 0:
        return False
    r = abs(x / y)
    return 1.0 / factor <= r <= factor


def _cmp(x: float, y: float, smaller: str, larger: str, same: str = "about the same", rel: float = 0.1) -> str:
    """Words for x against y: ``smaller`` / ``larger`` / ``same`` (within ``rel`` of y)."""
    if not (math.isfinite(x) and math.isfinite(y)):
        return "not comparable"
    if abs(x - y) <= rel * max(abs(x), abs(y)):
        return same
    return smaller if x < y else larger


def _sigma_sentence(a: RolloutAnalysis, pol: str, demo: str) -> tuple[str, int]:
    """The headline comparison; the sign is +1 when the policy scores better, −1 worse, 0 not distinguishable."""
    sp = [t.sigma_pa for t in a.trials_of(pol)]
    sd = [t.sigma_pa for t in a.trials_of(demo)]
    gp, gd = a.group(pol), a.group(demo)
    assert gp is not None and gd is not None
    auc = auc_better(sp, sd)
    lo, hi = bootstrap_auc(sp, sd)
    sign = 1 if lo > 0.5 else -1 if hi < 0.5 else 0
    verdict = {1: "better than", -1: "worse than", 0: "not distinguishable from"}[sign]
    return (f"{label(pol)} scores σ = {gp.sigma_pa:.0f} Pa (n = {gp.n}) against {gd.sigma_pa:.0f} Pa "
            f"(n = {gd.n}) for its demonstrations ({label(demo)}): {verdict} them "
            f"(P[a {label(pol)} trial has the lower σ] = {100 * auc:.0f} %, 95 % interval "
            f"{100 * lo:.0f}–{100 * hi:.0f} %).", sign)


def _split_sentence(gp: GroupMetrics, gd: GroupMetrics, a: RolloutAnalysis) -> tuple[str, str]:
    """σ² split into the start transient and the rest; returns (sentence, the part with the larger gap)."""
    dt = gd.transient_variance - gp.transient_variance
    dr = gd.steady_variance - gp.steady_variance
    total = dt + dr
    main = "transient" if abs(dt) >= abs(dr) else "steady"
    if dt * dr >= 0 and total != 0:
        parts = (f"the start transient accounts for {dt:.0f} Pa² ({_fmt(dt / total, pct=True)}) and the rest of "
                 f"the trial for {dr:.0f} Pa²")
    else:
        against = "start transient" if main == "steady" else "rest of the trial"
        parts = (f"the start transient accounts for {dt:.0f} Pa² and the rest of the trial for {dr:.0f} Pa²: the "
                 f"{against} works against the gap")
    return (f"Mean σ²: {label(gd.dataset)} {gd.variance:.0f} Pa² ({gd.transient_variance:.0f} from the start "
            f"transient, the first {a.transient_s:g} s after the discard window, {gd.steady_variance:.0f} from "
            f"the rest), {label(gp.dataset)} {gp.variance:.0f} Pa² ({gp.transient_variance:.0f} + "
            f"{gp.steady_variance:.0f}). Of the difference ({total:.0f} Pa²) {parts}. (The transient holds "
            f"{_fmt(gd.transient_time_share, pct=True)} and {_fmt(gp.transient_time_share, pct=True)} of the "
            f"scored samples: a variance spread evenly over the trial would put that share of σ² there.)", main)


def _start_sentences(a: RolloutAnalysis, pol: str, demo: str) -> list[str]:
    out = []
    for start in START_CLASSES:
        gp, gd = a.group(pol, start), a.group(demo, start)
        assert gp is not None and gd is not None
        if gp.n == 0 or gd.n == 0:
            out.append(f"From {start} starts there is nothing to compare ({label(pol)} {gp.n}, "
                       f"{label(demo)} {gd.n} trials).")
            continue
        out.append(
            f"From {start} starts ({gp.n} vs {gd.n} trials) {label(pol)}'s σ is {gp.sigma_pa:.0f} vs "
            f"{gd.sigma_pa:.0f} Pa; it settles to its own level in {_fmt(gp.settle_own_s, 1)} vs "
            f"{_fmt(gd.settle_own_s, 1)} s ({_cmp(gp.settle_own_s, gd.settle_own_s, 'faster', 'slower')}), "
            f"overshoots it by {_fmt(gp.overshoot_own_pa)} vs {_fmt(gd.overshoot_own_pa)} Pa "
            f"({_cmp(gp.overshoot_own_pa, gd.overshoot_own_pa, 'less', 'more')}), and "
            f"{_fmt(gp.transient_variance)} vs {_fmt(gd.transient_variance)} Pa² of its σ² is the start "
            f"transient.")
    return out


def _mix_sentence(a: RolloutAnalysis, pol: str, demo: str) -> str | None:
    """σ of the policy re-weighted to the demonstrations' mix of low and high starts."""
    gp_all, gd_all = a.group(pol), a.group(demo)
    assert gp_all is not None and gd_all is not None
    share_p = len(a.trials_of(pol, "high")) / gp_all.n
    share_d = len(a.trials_of(demo, "high")) / gd_all.n
    cls = {s: (a.group(pol, s), a.group(demo, s)) for s in START_CLASSES}
    if any(gp is None or gp.n == 0 or gd is None or gd.n == 0 for gp, gd in cls.values()):
        return (f"High starts are {100 * share_p:.0f} % of {label(pol)}'s trials and {100 * share_d:.0f} % "
                f"of {label(demo)}'s; a start class is missing on one side, so the mix cannot be adjusted for.")
    gp_lo, gp_hi = cls["low"][0], cls["high"][0]
    assert gp_lo is not None and gp_hi is not None
    adjusted = (1 - share_d) * gp_lo.sigma_pa + share_d * gp_hi.sigma_pa
    gap, left = gd_all.sigma_pa - gp_all.sigma_pa, gd_all.sigma_pa - adjusted
    if abs(gap) < 1.0:
        what = "there is no gap to account for"
    elif abs(share_p - share_d) < 0.05:
        what = "the mix is the same, so it does not account for the gap"
    elif abs(left) < 0.5 * abs(gap):
        what = "the different mix of starts accounts for most of the gap"
    else:
        what = "the mix of starts does not account for the gap"
    return (f"High starts are {100 * share_p:.0f} % of {label(pol)}'s trials and {100 * share_d:.0f} % of "
            f"{label(demo)}'s; re-weighted to the demonstrations' mix, {label(pol)}'s σ would be "
            f"{adjusted:.0f} Pa (gap {left:.0f} Pa instead of {gap:.0f} Pa): {what}.")


def _action_sentence(gp: GroupMetrics, gd: GroupMetrics) -> tuple[str, bool, bool]:
    """Jitter and proportional response; returns (sentence, policy smoother, policy more proportional)."""
    smoother = math.isfinite(gp.dmove_rms_mm) and math.isfinite(gd.dmove_rms_mm) \
        and gp.dmove_rms_mm < 0.9 * gd.dmove_rms_mm
    more_prop = math.isfinite(gp.r2) and math.isfinite(gd.r2) and gp.r2 > gd.r2 + 0.05
    return (f"After the discard window {label(gp.dataset)}'s step-to-step change of the move is "
            f"{_fmt(gp.dmove_rms_mm, 3)} vs {_fmt(gd.dmove_rms_mm, 3)} mm "
            f"({_cmp(gp.dmove_rms_mm, gd.dmove_rms_mm, 'smoother', 'more jittery')}), its lag-1 "
            f"autocorrelation {_fmt(gp.move_ac1, 2)} vs {_fmt(gd.move_ac1, 2)}, and a proportional response "
            f"to the pressure error explains R² = {_fmt(gp.r2, 2)} vs {_fmt(gd.r2, 2)} of its moves "
            f"(slope {_fmt(gp.slope_mm_kpa, 3)} vs {_fmt(gd.slope_mm_kpa, 3)} mm/kPa); the bias is "
            f"{_fmt(gp.bias_pa)} vs {_fmt(gd.bias_pa)} Pa.", smoother, more_prop)


def _conclusion(sign: int, main: str, smoother: bool, more_prop: bool, pol: str, demo: str,
                gp: GroupMetrics, gd: GroupMetrics) -> str:
    if sign == 0:
        return (f"**Conclusion:** the σ difference between {label(pol)} and {label(demo)} is within the "
                f"trial-to-trial spread (the interval includes 50 %), so these rollouts show no difference "
                f"that needs explaining.")
    if sign < 0:
        part = "start transient" if main == "transient" else "rest of the trial"
        return (f"**Conclusion:** {label(pol)} scores worse than its demonstrations here (as in the paper); the "
                f"larger part of the gap is in the {part}.")
    if main == "transient":
        faster = _cmp(gp.settle_own_s, gd.settle_own_s, "faster", "slower") == "faster"
        less = _cmp(gp.overshoot_own_pa, gd.overshoot_own_pa, "less", "more") == "less"
        if faster or less:
            how = " and ".join(w for w, ok in (("settles faster", faster), ("overshoots less", less)) if ok)
            return (f"**Conclusion:** most of {label(pol)}'s advantage is in the start transient: it {how} "
                    f"than the operator, so less of the start is left in the scored window.")
        return (f"**Conclusion:** most of the σ² gap is in the start transient, but neither the settle time nor "
                f"the overshoot measured here is better for {label(pol)}: the numbers do not explain it.")
    if smoother and more_prop:
        head = (f"**Conclusion:** most of {label(pol)}'s advantage is in the steady part of the trial, where its "
                f"moves are smoother and more predictable from the pressure error than the operator's")
        if _similar(gp.slope_mm_kpa, gd.slope_mm_kpa):
            return (f"{head}, with a similar average response ({_fmt(gp.slope_mm_kpa, 3)} vs "
                    f"{_fmt(gd.slope_mm_kpa, 3)} mm/kPa): it reproduces the operator's average response without "
                    f"the operator's reaction noise.")
        return (f"{head}; but its average response differs ({_fmt(gp.slope_mm_kpa, 3)} vs "
                f"{_fmt(gd.slope_mm_kpa, 3)} mm/kPa), so it is not simply the operator's average response without "
                f"the noise.")
    if smoother:
        return (f"**Conclusion:** most of the advantage is in the steady part, where {label(pol)}'s moves are "
                f"smoother, but not more proportional to the pressure error (R² not higher): the smoothing, not "
                f"a learned pressure response, is what the numbers point to.")
    return (f"**Conclusion:** most of the advantage is in the steady part of the trial, but {label(pol)}'s moves "
            f"are not smoother than the operator's: the action statistics measured here do not explain it.")


def explanation(a: RolloutAnalysis, pol: str = "eval_teleop", demo: str = "teleop") -> list[str]:
    """The section's sentences, each computed from the measured values."""
    gp, gd = a.group(pol), a.group(demo)
    if gp is None or gd is None or gp.n == 0 or gd.n == 0:
        missing = [label(k) for k, g in ((pol, gp), (demo, gd)) if g is None or g.n == 0]
        return [f"No explanation: no trials of {' and '.join(missing)} to compare."]
    headline, sign = _sigma_sentence(a, pol, demo)
    split, main = _split_sentence(gp, gd, a)
    act, smoother, more_prop = _action_sentence(gp, gd)
    out = [headline, split, *_start_sentences(a, pol, demo)]
    mix = _mix_sentence(a, pol, demo)
    if mix:
        out.append(mix)
    out += [act, _conclusion(sign, main, smoother, more_prop, pol, demo, gp, gd)]
    context = _context_sentence(a)
    if context:
        out.append(context)
    return out


def _context_sentence(a: RolloutAnalysis, pol: str = "eval_pi", demo: str = "pi") -> str | None:
    """The same two measures for the other policy and its teacher, for comparison (None without trials)."""
    gp, gd = a.group(pol), a.group(demo)
    if gp is None or gd is None or gp.n == 0 or gd.n == 0:
        return None
    return (f"For comparison, {label(pol)} against {label(demo)}: σ {gp.sigma_pa:.0f} vs {gd.sigma_pa:.0f} Pa, "
            f"step-to-step change {_fmt(gp.dmove_rms_mm, 3)} vs {_fmt(gd.dmove_rms_mm, 3)} mm "
            f"({_cmp(gp.dmove_rms_mm, gd.dmove_rms_mm, 'smoother', 'more jittery')}), R² {_fmt(gp.r2, 2)} vs "
            f"{_fmt(gd.r2, 2)}.")


def rollout_section(analysis: RolloutAnalysis) -> str:
    """The report's markdown section: two tables (starts and σ; actions), definitions and the sentences."""
    a = analysis
    parts = [
        HEADING, "",
        "Per dataset and start class: how the trials start, and how much of the start is left in σ:", "",
        *_table(a, _TABLE_START), "",
        "How they move the gripper:", "",
        *_table(a, _TABLE_ACTION), "",
        _skipped_line(a), "",
        _definitions(a), "",
        *[s + "\n" for s in explanation(a)],
    ]
    return "\n".join(parts).rstrip() + "\n"


# ---------------------------------------------------------------------------
# The figure
# ---------------------------------------------------------------------------


def _band(traces: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean, 25th and 75th percentile per grid point, and the count of trials there."""
    m = np.vstack(traces)
    count = np.sum(np.isfinite(m), axis=0)
    mean, q1, q3 = (np.full(m.shape[1], np.nan) for _ in range(3))
    ok = count > 0
    mean[ok] = np.nanmean(m[:, ok], axis=0)
    q1[ok], q3[ok] = np.nanpercentile(m[:, ok], [25, 75], axis=0)
    return mean, q1, q3, count


def rollout_figure(analysis: RolloutAnalysis, path: Path) -> bool:
    """Mean error and mean move vs time since regulation start, low and high starts, one line per
    dataset (shaded: inter-quartile range of the error).  False, and no file, without matplotlib."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return False
    a = analysis
    fig = Figure(figsize=(11, 7), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(START_CLASSES), sharex=True, sharey="row")
    for col, start in enumerate(START_CLASSES):
        top, bottom = axes[0][col], axes[1][col]
        for i, ds in enumerate(a.datasets):
            trials = a.trials_of(ds, start)
            if not trials:
                continue
            colour = f"C{i}"
            mean, q1, q3, _ = _band([t.error_trace for t in trials])
            top.plot(a.grid, mean, color=colour, label=f"{label(ds)} (n = {len(trials)})")
            top.fill_between(a.grid, q1, q3, color=colour, alpha=0.15, linewidth=0)
            move, _, _, _ = _band([t.move_trace for t in trials])
            bottom.plot(a.grid, move, color=colour)
        for ax in (top, bottom):
            ax.axvline(a.discard_s, color="0.5", linestyle=":", linewidth=1)
            ax.axhline(0.0, color="0.7", linewidth=0.8)
        top.set_title(f"{start} starts")
        if top.get_legend_handles_labels()[0]:
            top.legend(fontsize=8, loc="upper right")
        bottom.set_xlabel("time since regulation start (s)")
    axes[0][0].set_ylabel("P − reference (Pa)")
    axes[1][0].set_ylabel("mean move (mm per step)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return True
