"""Scoring trials and comparing agents the way the paper does (``squeezelab score``).

(Over 400 lines on purpose: every metric of the paper, with its statistics, in one module that
the CLI, the report and the plots all read.)

Everything here is a pure computation on trial files or numbers: it reads, never
writes, and never prints.  :mod:`squeezelab.cli.score` presents the results and
:mod:`squeezelab.plots` draws them.

Per trial (:func:`score_trial`)
    σ, the *score*: the population standard deviation (Pa) of
    ``/observations/pressure`` over the samples whose ``/time`` is at least the
    discard window (2 s by default; :func:`squeezelab.metrics.sigma`).  The flow
    rate (g/s) and RMSE (g) of a least-squares line through the scale readings
    over the same window (:func:`squeezelab.metrics.scale_fit`).  Duration (the
    last ``/time``) and the stop reason.  Pressure samples that are not finite
    (NaN, a dropped reading) are left out of σ, never silently: the trial keeps
    their count (``nonfinite_samples``, ``nonfinite_in_window``) and
    :meth:`ScoreReport.notes` says, per trial, how many there were.

Trials left out (:class:`LeftOut`), each with its path, one of
:data:`LEFT_OUT_REASONS` and a detail
    ``unreadable``: not HDF5, truncated, a required name missing, shapes that
    disagree, no finite pressure in the window.  ``incomplete``: the root
    attribute ``complete`` is false (Ctrl-C, fault), or an unfinished write
    (``.episode_*.hdf5.partial``).  ``too short``: fewer than two samples at or
    after the discard window, so σ is undefined.

Groups (:func:`group_key`)
    ``by="agent"`` (default): the root attribute ``agent``; when a trial also has
    the attribute ``trained_on`` (see below) the key is ``"<agent>:<trained_on>"``,
    so two learned policies trained on different data never merge.
    ``by="dataset"``: the dataset folder the trial was found in, as given.

Comparisons of two groups A and B (:func:`compare`), lower σ being better
    Gaussian, the paper's assumption: P[A better] = Φ((μB − μA) / √(sA² + sB²)),
    with μ the mean and s the sample standard deviation (ddof = 1) of each
    group's σ.  With the paper's (93, 30) vs (144, 56) this is 0.789, which the
    paper reports as 78 % (truncated to a whole percent; rounding gives 79 %).
    Empirical: the Mann–Whitney AUC, P[X_A < X_B] + ½ P[X_A = X_B] over all
    pairs of trials, computed from ranks, with a percentile bootstrap 95 %
    interval (both groups resampled with replacement, ``reps`` times, from
    ``numpy.random.default_rng(seed)``: the same input gives the same interval).
    Beats-best: the share of A's trials whose σ is strictly below B's best
    (lowest) σ -- the paper's "40 % of the teleoperation demonstrations score
    better than the best-case manual performance".

The paper's figures (:data:`PAPER`, from :mod:`squeezelab.paper`; ``--reference paper``) and the pairing rule
    A group is matched to one of the paper's datasets by its trials' attributes:
    ``agent`` = ``"manual"``, ``"teleop"`` or ``"pi"`` match the manual, Teleop
    and PI datasets; ``agent`` = ``"act"`` with ``trained_on`` = ``"pi"`` or
    ``"teleop"`` (the agent that collected the policy's training data, set by
    the evaluation run; :data:`squeezelab.episodes.TRAINED_ON`) match Π_PI and
    Π_Teleop.  Nothing else is guessed: an ``act`` trial without ``trained_on``,
    or any other agent, matches nothing.  A dataset-folder group matches only
    when all its scored trials match the same paper dataset.

Histograms (:func:`histogram`): 25 Pa bins [0, 25), [25, 50), ... [375, 400],
the last one closed, and one more bin gathering every σ above 400, as in the
paper's figure.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Literal, Sequence

import numpy as np

from squeezelab import paper
from squeezelab.episodes import (
    PRESSURE, TIME, TRAINED_ON, EpisodeError, list_episodes, read_episode,
)
from squeezelab.metrics import DISCARD_S, scale_fit, sigma
from squeezelab.paper import PaperFigures

GroupBy = Literal["agent", "dataset"]

BIN_WIDTH_PA = paper.HIST_BIN_WIDTH_PA
BIN_CAP_PA = paper.HIST_CAP_PA

LEFT_OUT_REASONS = ("incomplete", "too short", "unreadable")
BOOTSTRAP_REPS = 2000
BOOTSTRAP_SEED = 0
PARTIAL_GLOB = ".episode_*.hdf5.partial"

# Above this many trial pairs (n_A * n_B) the bootstrap resamples one replicate at
# a time from ranks instead of holding an n_A x n_B comparison matrix in memory.
_MATRIX_PAIRS_MAX = 4_000_000

# The root attributes score reads (read_episode adds agent, complete, schema_version).
_ATTRS = ("stop_reason", "trial", "bottle", TRAINED_ON)


# ---------------------------------------------------------------------------
# One trial
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TrialScore:
    """The paper's measures of one trial, and what is needed to group it."""

    path: str
    dataset: str
    agent: str
    trained_on: str | None
    trial: int | None
    bottle: int | None
    sigma_pa: float
    samples: int            # pressure samples in the window (t >= discard)
    flow_g_s: float         # NaN when fewer than 3 scale readings in the window
    rmse_g: float
    scale_readings: int     # scale readings in the window
    duration_s: float
    stop_reason: str
    nonfinite_samples: int = 0      # pressure samples that are NaN or infinite, in the whole trial
    nonfinite_in_window: int = 0    # ... of them at t >= discard: left out of σ

    def group(self, by: GroupBy) -> str:
        return group_key(self.agent, self.trained_on, self.dataset, by)

    @property
    def reference(self) -> str | None:
        return reference_key(self.agent, self.trained_on)

    def note(self) -> str | None:
        """One line when the trial's pressure series has non-finite samples (else None)."""
        if not self.nonfinite_samples:
            return None
        total = self.samples + self.nonfinite_in_window
        where = (f"{self.nonfinite_in_window} of the {total} in the scored window, left out of σ "
                 f"(σ is over the {self.samples} finite ones)" if self.nonfinite_in_window
                 else "none in the scored window")
        return (f"{self.path}: {self.nonfinite_samples} pressure sample(s) are NaN or infinite; {where}")


@dataclass(frozen=True)
class LeftOut:
    """A trial file that could not be scored: its path, why (one of
    :data:`LEFT_OUT_REASONS`), and a one-line detail.  ``agent`` is known when
    the file's attributes could be read."""

    path: str
    dataset: str
    reason: str
    detail: str
    agent: str | None = None
    trained_on: str | None = None

    def group(self, by: GroupBy) -> str | None:
        if by == "dataset":
            return self.dataset
        if self.agent is None:
            return None
        return group_key(self.agent, self.trained_on, self.dataset, by)


@dataclass(frozen=True)
class InputProblem:
    """A command-line input that yielded no trial file at all (missing, empty folder)."""

    path: str
    reason: str


def group_key(agent: str, trained_on: str | None, dataset: str, by: GroupBy) -> str:
    """The group a trial belongs to (see the module docstring for the rule)."""
    if by == "dataset":
        return dataset
    if by != "agent":
        raise ValueError(f"group by 'agent' or 'dataset', not {by!r}")
    return f"{agent}:{trained_on}" if trained_on else agent


def reference_key(agent: str | None, trained_on: str | None) -> str | None:
    """The paper dataset (a key of :data:`PAPER`) a trial's attributes match, or None."""
    if agent in (paper.MANUAL, paper.TELEOP, paper.PI):
        return agent
    if agent == "act" and trained_on in (paper.PI, paper.TELEOP):
        return f"act:{trained_on}"
    return None


def _opt_str(v: Any) -> str | None:
    if v is None:
        return None
    s = str(v).strip()
    return None if s in ("", "null", "None", "?") else s


def _opt_int(v: Any) -> int | None:
    try:
        return int(v)
    except (TypeError, ValueError):
        return None


def score_trial(path: str | Path, discard: float = DISCARD_S, dataset: str | None = None) -> TrialScore | LeftOut:
    """Score one trial file, or say why it is left out.  Opens the file read-only and
    reads only its attributes, time, pressure and scale (never the images).

    Never raises for a bad file: anything wrong with it becomes a :class:`LeftOut`.
    """
    path = Path(path)
    ds = dataset if dataset is not None else str(path.parent)
    try:
        ep = read_episode(path, gripper=False, phase=False, attrs=_ATTRS)
    except EpisodeError as e:
        return LeftOut(str(path), ds, "unreadable", _strip_path(str(e), path))
    except Exception as e:  # noqa: BLE001 - a bad file must never stop the run
        return LeftOut(str(path), ds, "unreadable", f"{type(e).__name__}: {e}")
    agent = _opt_str(ep.attrs.get("agent")) or "?"
    trained_on = _opt_str(ep.attrs.get(TRAINED_ON))
    stop = _opt_str(ep.attrs.get("stop_reason")) or "?"
    if not ep.complete:
        return LeftOut(str(path), ds, "incomplete", f"complete = False (stop reason: {stop})", agent, trained_on)
    t, p = ep.time, ep.pressure
    in_window = t >= discard
    n_window = int(in_window.sum())
    duration = float(t[-1]) if len(t) and math.isfinite(t[-1]) else 0.0
    if n_window < 2:
        return LeftOut(str(path), ds, "too short",
                       f"{n_window} sample(s) at or after the {discard:g} s discard window "
                       f"(trial lasts {duration:.2f} s)", agent, trained_on)
    n_valid = int((in_window & np.isfinite(p)).sum())
    if n_valid < 2:
        return LeftOut(str(path), ds, "unreadable",
                       f"{n_valid} finite /{PRESSURE} value(s) after {discard:g} s of /{TIME}", agent, trained_on)
    fit = scale_fit(ep.scale_time, ep.scale_weight, discard)
    bad = ~np.isfinite(p)
    return TrialScore(
        path=str(path), dataset=ds, agent=agent, trained_on=trained_on,
        trial=_opt_int(ep.attrs.get("trial")), bottle=_opt_int(ep.attrs.get("bottle")),
        sigma_pa=sigma(t, p, discard), samples=n_valid,
        flow_g_s=fit.slope, rmse_g=fit.rmse, scale_readings=fit.n,
        duration_s=duration, stop_reason=stop,
        nonfinite_samples=int(bad.sum()), nonfinite_in_window=int((bad & in_window).sum()),
    )


def _strip_path(msg: str, path: Path) -> str:
    """EpisodeError messages start with the path; the report shows the path already."""
    prefix = f"{path}: "
    return msg[len(prefix):] if msg.startswith(prefix) else msg


def find_trials(inputs: Iterable[str | Path]) -> tuple[list[tuple[Path, str]], list[LeftOut], list[InputProblem]]:
    """Expand command-line inputs into trial files.

    A folder yields its finished ``episode_*.hdf5`` files (its dataset is the
    folder as given); a file is taken as one trial of the dataset its parent
    folder is.  Unfinished writes (``.episode_*.hdf5.partial``) are left out as
    incomplete.  A missing path or a folder with no trial file is an
    :class:`InputProblem`.  Returns (files with their dataset, left out, problems).
    """
    files: list[tuple[Path, str]] = []
    left: list[LeftOut] = []
    problems: list[InputProblem] = []
    seen: set[Path] = set()
    for raw in inputs:
        p = Path(raw)
        if p.is_dir():
            ds = str(p)
            found = list_episodes(p)
            partial = sorted(p.glob(PARTIAL_GLOB))
            for q in partial:
                left.append(LeftOut(str(q), ds, "incomplete", "unfinished write (still being written, or the writer died)"))
            if not found and not partial:
                problems.append(InputProblem(str(p), "no trial files (episode_*.hdf5) in this folder"))
            for q in found:
                key = q.resolve()
                if key not in seen:
                    seen.add(key)
                    files.append((q, ds))
        elif p.is_file():
            key = p.resolve()
            if key not in seen:
                seen.add(key)
                files.append((p, str(p.parent)))
        elif p.exists():
            problems.append(InputProblem(str(p), "neither a folder nor a file"))
        else:
            problems.append(InputProblem(str(p), "no such file or folder"))
    return files, left, problems


# ---------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------


def normal_cdf(x: float) -> float:
    """Φ(x), the standard normal distribution function."""
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def gaussian_p_better(mu_a: float, sd_a: float, mu_b: float, sd_b: float) -> float:
    """P[X_A < X_B] for independent X_A ~ N(μA, sA²), X_B ~ N(μB, sB²): the paper's
    probability that A scores better (lower σ) than B, Φ((μB − μA)/√(sA² + sB²)).

    NaN when a mean or standard deviation is undefined; with both spreads zero
    it is 1, ½ or 0 as μA is below, equal to or above μB.
    """
    vals = (mu_a, sd_a, mu_b, sd_b)
    if not all(math.isfinite(v) for v in vals) or sd_a < 0 or sd_b < 0:
        return math.nan
    spread = math.hypot(sd_a, sd_b)
    diff = mu_b - mu_a
    if spread == 0.0:
        return 1.0 if diff > 0 else 0.5 if diff == 0 else 0.0
    return normal_cdf(diff / spread)


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``x``, ties sharing the average of the ranks they span."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    # start index of each run of equal values, and the run each sorted item is in
    new_run = np.concatenate(([True], xs[1:] != xs[:-1]))
    starts = np.flatnonzero(new_run)
    ends = np.concatenate((starts[1:], [len(xs)]))
    run_rank = (starts + 1 + ends) / 2.0          # mean of ranks starts+1 .. ends
    ranks = np.empty(len(x), dtype=np.float64)
    ranks[order] = np.repeat(run_rank, ends - starts)
    return ranks


def auc_better(a: Sequence[float], b: Sequence[float]) -> float:
    """Empirical P[A better than B] = P[X_A < X_B] + ½ P[X_A = X_B] over all pairs
    (the Mann–Whitney U of B over A, divided by n_A n_B), from average ranks."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    na, nb = len(a), len(b)
    if na == 0 or nb == 0:
        return math.nan
    ranks = average_ranks(np.concatenate((a, b)))
    u_a = ranks[:na].sum() - na * (na + 1) / 2.0   # pairs with a > b, ties counted ½
    return float(1.0 - u_a / (na * nb))


def bootstrap_auc(a: Sequence[float], b: Sequence[float], reps: int = BOOTSTRAP_REPS,
                  seed: int = BOOTSTRAP_SEED, level: float = 0.95,
                  matrix_pairs_max: int = _MATRIX_PAIRS_MAX) -> tuple[float, float]:
    """Percentile bootstrap interval of :func:`auc_better`: both groups resampled with
    replacement ``reps`` times from ``numpy.random.default_rng(seed)``.

    Each replicate is the AUC of the resampled groups.  For groups of moderate size
    it is computed at once for all replicates as w_Aᵀ K w_B / (n_A n_B), with K the
    fixed pairwise comparison matrix and w the resampling counts; larger groups
    fall back to one rank computation per replicate (the same estimator).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    na, nb = len(a), len(b)
    if na == 0 or nb == 0 or reps < 1:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    if na * nb <= matrix_pairs_max:
        k = (a[:, None] < b[None, :]).astype(np.float64) + 0.5 * (a[:, None] == b[None, :])
        wa = _resample_counts(rng, na, reps)
        wb = _resample_counts(rng, nb, reps)
        stats = np.einsum("ri,ri->r", wa @ k, wb) / (na * nb)
    else:
        stats = np.empty(reps)
        for r in range(reps):
            ia = rng.integers(0, na, na)
            ib = rng.integers(0, nb, nb)
            stats[r] = auc_better(a[ia], b[ib])
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(stats, [tail, 1.0 - tail])
    return (float(lo), float(hi))


def seeds_auc(pairs: Sequence[tuple[Sequence[float], Sequence[float]]], reps: int = BOOTSTRAP_REPS,
              seed: int = BOOTSTRAP_SEED, level: float = 0.95) -> tuple[float, float, float]:
    """P[A better than B] over several study seeds, with an interval for seed *and* trial variance.

    ``pairs`` holds, per seed, the scores of A's and of B's trials (each seed trained its own
    pair of policies).  The estimate is the mean of the per-seed AUCs (:func:`auc_better`): the
    chance that, for a seed drawn at random, a trial of its A beats a trial of its B.  The interval
    is a two-level percentile bootstrap: each of ``reps`` replicates draws as many seeds as there
    are, with replacement, then resamples each drawn seed's A and B trials with replacement, and
    averages the drawn seeds' AUCs -- so the spread between seeds (datasets and training) and the
    spread between the trials within one evaluation both widen it.  With one seed it is
    :func:`bootstrap_auc`'s interval; with few seeds the seed level is coarse (3 seeds give 10
    distinct draws).  Returns (estimate, low, high); NaNs when a seed has no trials of A or B.
    """
    groups = [(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)) for a, b in pairs]
    if not groups or any(len(a) == 0 or len(b) == 0 for a, b in groups) or reps < 1:
        return (math.nan, math.nan, math.nan)
    estimate = float(np.mean([auc_better(a, b) for a, b in groups]))
    rng = np.random.default_rng(seed)
    n_seeds = len(groups)
    # every drawn slot (replicate r, slot j) gets its own trial resample of the seed it draws
    drawn = rng.integers(0, n_seeds, (reps, n_seeds))
    stats = np.zeros(reps)
    for s, (a, b) in enumerate(groups):
        slots = np.argwhere(drawn == s)                 # (replicate, slot) pairs that drew seed s
        if not len(slots):
            continue
        k = (a[:, None] < b[None, :]).astype(np.float64) + 0.5 * (a[:, None] == b[None, :])
        wa = _resample_counts(rng, len(a), len(slots))
        wb = _resample_counts(rng, len(b), len(slots))
        auc = np.einsum("ri,ri->r", wa @ k, wb) / (len(a) * len(b))
        np.add.at(stats, slots[:, 0], auc)
    stats /= n_seeds
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(stats, [tail, 1.0 - tail])
    return (estimate, float(lo), float(hi))


def _resample_counts(rng: np.random.Generator, n: int, reps: int) -> np.ndarray:
    """(reps, n) float array: how often each of n items is drawn in each of ``reps``
    resamples of size n with replacement."""
    idx = rng.integers(0, n, (reps, n)) + n * np.arange(reps)[:, None]
    return np.bincount(idx.ravel(), minlength=reps * n).reshape(reps, n).astype(np.float64)


def histogram(scores: Sequence[float], width: float = BIN_WIDTH_PA, cap: float = BIN_CAP_PA) -> tuple[np.ndarray, np.ndarray]:
    """The paper's histogram: bins of ``width`` from 0 to ``cap`` ([0, w), [w, 2w), ...,
    the last regular one closed at ``cap``), plus one final bin of every score
    above ``cap``.  Returns (edges of the regular bins, counts); ``counts`` has one
    more entry than there are regular bins: the > cap bin.  Non-finite scores are
    not counted; negative ones (not a standard deviation) are refused.
    """
    if not (width > 0 and cap > 0) or not math.isclose(cap / width, round(cap / width)):
        raise ValueError(f"cap ({cap}) must be a positive multiple of the bin width ({width})")
    s = np.asarray(scores, dtype=np.float64)
    s = s[np.isfinite(s)]
    if (s < 0).any():
        raise ValueError("scores are standard deviations: none can be negative")
    nbins = int(round(cap / width))
    edges = np.arange(nbins + 1) * width
    regular, _ = np.histogram(s[s <= cap], bins=edges)
    counts = np.append(regular, int((s > cap).sum()))
    return edges, counts


# ---------------------------------------------------------------------------
# The paper's figures
# ---------------------------------------------------------------------------


# All of them live in squeezelab.paper; these names are the same objects.

PAPER: dict[str, PaperFigures] = paper.DATASETS
"""The paper's datasets, keyed by :func:`reference_key` (:data:`squeezelab.paper.DATASETS`)."""

PAPER_P_BETTER: dict[tuple[str, str], float] = paper.P_BETTER
"""P[A better than B] as the paper states it (Gaussian; 78 %)."""

PAPER_BEATS_BEST: dict[tuple[str, str], float] = paper.BEATS_BEST
"""Share of A's trials better than B's best, as the paper states it (40 %)."""

_PAPER_ORDER = paper.ORDER


# ---------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------


@dataclass
class GroupSummary:
    """One group's σ distribution: count, mean ± sd (ddof = 1), min, median, max, best
    trial, the counts of its left-out trials by reason, and the paper's figures
    when the group matches one of its datasets (and they were asked for)."""

    key: str
    n: int
    mean: float
    sd: float
    min: float
    median: float
    max: float
    best_path: str | None
    left_out: dict[str, int]
    reference: str | None = None        # key of PAPER the group matches (always computed)
    paper: PaperFigures | None = None   # set only with reference figures requested


@dataclass
class PairComparison:
    """P[A better than B], A being the group with the lower mean σ."""

    a: str
    b: str
    gaussian_p: float
    auc: float
    auc_lo: float
    auc_hi: float
    paper_p: float | None = None


@dataclass
class BeatsBest:
    """The share of ``group``'s trials with σ strictly below ``other``'s best σ."""

    group: str
    other: str
    other_best: float
    count: int
    n: int
    share: float
    paper_share: float | None = None


@dataclass
class ScoreReport:
    """Everything ``squeezelab score`` shows, in the order it shows it."""

    discard_s: float
    by: GroupBy
    trials: list[TrialScore]
    left_out: list[LeftOut]
    problems: list[InputProblem]
    groups: list[GroupSummary]
    pairs: list[PairComparison]
    beats_best: list[BeatsBest]
    histograms: dict[str, list[int]]
    bin_edges: list[float]
    reference: str | None = None
    bootstrap: dict[str, Any] = field(default_factory=dict)

    def scores_of(self, key: str) -> np.ndarray:
        return np.array([t.sigma_pa for t in self.trials if t.group(self.by) == key])

    def notes(self) -> list[str]:
        """One line per scored trial with something to say (non-finite pressure samples)."""
        return [n for n in (t.note() for t in self.trials) if n]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (NaN and infinities become None)."""
        d = {
            "schema": "squeezelab.score/1",
            "discard_s": self.discard_s,
            "group_by": self.by,
            "reference": self.reference,
            "bootstrap": self.bootstrap,
            "histogram": {"bin_width_pa": BIN_WIDTH_PA, "cap_pa": BIN_CAP_PA, "edges_pa": self.bin_edges,
                          "counts_note": "one count per bin, then the count above cap_pa",
                          "counts": self.histograms},
            "groups": [_group_dict(g) for g in self.groups],
            "pairs": [asdict(p) for p in self.pairs],
            "beats_best": [asdict(b) for b in self.beats_best],
            "trials": [{**asdict(t), "group": t.group(self.by)} for t in self.trials],
            "left_out": [{**asdict(x), "group": x.group(self.by)} for x in self.left_out],
            "problems": [asdict(p) for p in self.problems],
            "notes": self.notes(),
            "paper": {k: asdict(v) for k, v in PAPER.items()} if self.reference else None,
        }
        return _clean(d)


def _group_dict(g: GroupSummary) -> dict[str, Any]:
    d = asdict(g)
    d["paper"] = asdict(g.paper) if g.paper is not None else None
    return d


def _clean(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (np.floating, np.integer)):
        return _clean(x.item())
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def summarise(scores: Sequence[float]) -> tuple[float, float, float, float, float]:
    """(mean, sd with ddof = 1, min, median, max) of a group's σ; NaN where undefined."""
    s = np.asarray(scores, dtype=np.float64)
    if len(s) == 0:
        return (math.nan,) * 5
    sd = float(np.std(s, ddof=1)) if len(s) > 1 else math.nan
    return (float(np.mean(s)), sd, float(np.min(s)), float(np.median(s)), float(np.max(s)))


def _order_groups(keys: Iterable[str], by: GroupBy, first_seen: Sequence[str]) -> list[str]:
    keys = set(keys)
    if by == "dataset":
        return [k for k in first_seen if k in keys]
    known = [k for k in _PAPER_ORDER if k in keys]
    return known + sorted(keys - set(known))


def build_report(trials: Sequence[TrialScore], left_out: Sequence[LeftOut] = (),
                 problems: Sequence[InputProblem] = (), *, by: GroupBy = "agent",
                 discard: float = DISCARD_S, reference: str | None = None,
                 reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> ScoreReport:
    """Group the scored trials and compute every summary and comparison."""
    if by not in ("agent", "dataset"):
        raise ValueError(f"group by 'agent' or 'dataset', not {by!r}")
    if reference not in (None, "paper"):
        raise ValueError(f"the only reference is 'paper', not {reference!r}")
    first_seen: list[str] = []
    for x in list(trials) + list(left_out):
        k = x.group(by)
        if k is not None and k not in first_seen:
            first_seen.append(k)
    members: dict[str, list[TrialScore]] = {}
    for t in trials:
        members.setdefault(t.group(by), []).append(t)
    dropped: dict[str, dict[str, int]] = {}
    for x in left_out:
        k = x.group(by)
        if k is not None:
            dropped.setdefault(k, {r: 0 for r in LEFT_OUT_REASONS})[x.reason] += 1
    order = _order_groups(set(members) | set(dropped), by, first_seen)

    groups: list[GroupSummary] = []
    for k in order:
        ts = members.get(k, [])
        s = np.array([t.sigma_pa for t in ts])
        mean, sd, lo, med, hi = summarise(s)
        best = ts[int(np.argmin(s))].path if len(ts) else None
        refs = {t.reference for t in ts}
        ref = refs.pop() if len(refs) == 1 else None
        groups.append(GroupSummary(
            key=k, n=len(ts), mean=mean, sd=sd, min=lo, median=med, max=hi, best_path=best,
            left_out=dropped.get(k, {r: 0 for r in LEFT_OUT_REASONS}), reference=ref,
            paper=PAPER.get(ref) if reference == "paper" and ref is not None else None,
        ))

    scored = [g for g in groups if g.n > 0]
    by_key = {g.key: np.array([t.sigma_pa for t in members[g.key]]) for g in scored}
    pairs: list[PairComparison] = []
    for i, g1 in enumerate(scored):
        for g2 in scored[i + 1:]:
            ga, gb = (g2, g1) if g2.mean < g1.mean else (g1, g2)
            a, b = by_key[ga.key], by_key[gb.key]
            lo_ci, hi_ci = bootstrap_auc(a, b, reps=reps, seed=seed)
            paper_p = None
            if reference == "paper" and ga.reference and gb.reference:
                if (ga.reference, gb.reference) in PAPER_P_BETTER:
                    paper_p = PAPER_P_BETTER[(ga.reference, gb.reference)]
                elif (gb.reference, ga.reference) in PAPER_P_BETTER:
                    paper_p = 1.0 - PAPER_P_BETTER[(gb.reference, ga.reference)]
            pairs.append(PairComparison(
                a=ga.key, b=gb.key, gaussian_p=gaussian_p_better(ga.mean, ga.sd, gb.mean, gb.sd),
                auc=auc_better(a, b), auc_lo=lo_ci, auc_hi=hi_ci, paper_p=paper_p,
            ))

    beats: list[BeatsBest] = []
    for ga in scored:
        for gb in scored:
            if ga is gb:
                continue
            a = by_key[ga.key]
            count = int((a < gb.min).sum())
            paper_share = None
            if reference == "paper" and (ga.reference, gb.reference) in PAPER_BEATS_BEST:
                paper_share = PAPER_BEATS_BEST[(ga.reference, gb.reference)]
            beats.append(BeatsBest(group=ga.key, other=gb.key, other_best=gb.min, count=count,
                                   n=len(a), share=count / len(a), paper_share=paper_share))

    edges = histogram([])[0]
    hists = {g.key: [int(c) for c in histogram(by_key[g.key])[1]] for g in scored}
    return ScoreReport(
        discard_s=discard, by=by, trials=list(trials), left_out=list(left_out), problems=list(problems),
        groups=groups, pairs=pairs, beats_best=beats, histograms=hists,
        bin_edges=[float(e) for e in edges], reference=reference,
        bootstrap={"reps": reps, "seed": seed, "level": 0.95, "method": "percentile"},
    )


def score_paths(inputs: Iterable[str | Path], *, discard: float = DISCARD_S, by: GroupBy = "agent",
                reference: str | None = None, reps: int = BOOTSTRAP_REPS,
                seed: int = BOOTSTRAP_SEED) -> ScoreReport:
    """Find, score, group and compare: what ``squeezelab score`` computes."""
    if not math.isfinite(discard) or discard < 0:
        raise ValueError(f"the discard window must be a finite number of seconds >= 0, not {discard}")
    files, left, problems = find_trials(inputs)
    scored: list[TrialScore] = []
    for path, ds in files:
        r = score_trial(path, discard, ds)
        if isinstance(r, TrialScore):
            scored.append(r)
        else:
            left.append(r)
    return build_report(scored, left, problems, by=by, discard=discard, reference=reference, reps=reps, seed=seed)
