"""The paper's figures, drawn with matplotlib (the optional ``[plot]`` extra).

:func:`score_histograms` draws the agent-comparison histograms (one panel per
group, 25 Pa bins, the last bin gathering every σ above 400 Pa, the mean
marked); :func:`trial_figure` draws one trial the way the paper's task
characterisation figure shows it (pressure, gripper opening, scale weight
against time, the discarded window shaded, the scale's line fit).

matplotlib is imported only when a figure is drawn, and only through its Agg
(file) backend, without pyplot: no display is needed and no global state is
touched.  Without matplotlib, :class:`PlotsUnavailable` says how to install it.

A figure is one whole artefact (:mod:`squeezelab.outputs`): :func:`publish_figure` draws it
into a temporary file beside its final name and publishes it whole, refusing to replace an
existing file without ``overwrite`` or to write over (or into) an input.  The format is the
final name's suffix (PNG without one), never the temporary's.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from squeezelab.episodes import COMMAND_WIDTH, read_episode
from squeezelab.metrics import scale_fit, sigma
from squeezelab.paper import DISCARD_S
from squeezelab.paper import HIST_BIN_WIDTH_PA as BIN_WIDTH_PA, HIST_CAP_PA as BIN_CAP_PA
from squeezelab.scoring import ScoreReport, histogram

INSTALL_HINT = "pip install 'squeezelab[plot]'"


class PlotsUnavailable(RuntimeError):
    """matplotlib is not installed; the message is the one line that says how to get it."""


def _figure(width: float, height: float) -> Any:
    """A new matplotlib Figure bound to the Agg canvas (no pyplot, no display)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise PlotsUnavailable(f"plots need matplotlib: {INSTALL_HINT}") from None
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_format(out: str | Path) -> str:
    """The image format a figure named ``out`` is written in: its suffix, PNG without one.
    Raises ValueError (one line, naming the formats there are) for a suffix matplotlib cannot write."""
    fmt = Path(out).suffix[1:].lower() or "png"
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
    except ImportError:
        return fmt                     # drawing will say how to install matplotlib
    known = FigureCanvasAgg.get_supported_filetypes()
    if fmt not in known:
        raise ValueError(f"{out}: matplotlib cannot write .{fmt} figures (use one of "
                         f"{', '.join('.' + k for k in sorted(known))})")
    return fmt


def _save(fig: Any, out: str | Path, dpi: int = 120, fmt: str | None = None) -> Path:
    """Write ``fig`` to ``out`` as it is (the caller publishes it, see :func:`publish_figure`)."""
    out = Path(out)
    fig.savefig(out, dpi=dpi, format=fmt or figure_format(out))
    return out


def publish_figure(draw: Callable[[Path, str], Any], out: str | Path, *, overwrite: bool = False,
                   inputs: Iterable[str | Path] = (), flag: str = "--out") -> Path:
    """``draw(tmp, fmt)`` writes the figure to a temporary file beside ``out``; it is published
    as ``out`` only when drawn whole (:func:`squeezelab.outputs.publish_file`: locked, refused
    when ``out`` exists without ``overwrite`` or is an input).  A failed write (a full disk, a
    read-only folder) is one :class:`squeezelab.outputs.OutputWriteError` naming ``out``, and
    nothing is left under ``out``."""
    from squeezelab.outputs import publish_file, write_error

    out = Path(out)
    fmt = figure_format(out)
    with publish_file(out, overwrite=overwrite, inputs=inputs, flag=flag) as tmp:
        try:
            draw(tmp, fmt)
        except OSError as e:
            raise write_error(out, e) from None
    return out


def _colour(i: int) -> str:
    cycle = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")
    return cycle[i % len(cycle)]


def score_histograms(report: ScoreReport, out: str | Path, width: float = BIN_WIDTH_PA,
                     cap: float = BIN_CAP_PA, fmt: str | None = None) -> Path:
    """Draw :func:`histogram_figure` and write it to ``out`` (``fmt``, else by its suffix); returns ``out``."""
    return _save(histogram_figure(report, width, cap), out, fmt=fmt)


def histogram_figure(report: ScoreReport, width: float = BIN_WIDTH_PA, cap: float = BIN_CAP_PA) -> Any:
    """One histogram panel per scored group, as in the paper's figure: ``width`` Pa
    bins, the last bar (hatched, labelled ">cap") gathering every σ above ``cap``,
    the group's mean as a dashed line (placed on the last bar when above ``cap``)
    and, with paper references, the paper's mean (dotted) or best (dash-dot)."""
    groups = [g for g in report.groups if g.n > 0]
    if not groups:
        raise ValueError("no scored group to plot")
    fig = _figure(7.5, 1.0 + 1.55 * len(groups))
    axes = fig.subplots(len(groups), 1, sharex=True, squeeze=False)[:, 0]
    nbins = int(round(cap / width))
    lefts = np.arange(nbins + 1) * width            # the last left edge is the > cap bar

    def xpos(v: float) -> float:
        return v if v <= cap else cap + width / 2.0

    for i, (ax, g) in enumerate(zip(axes, groups)):
        edges, counts = histogram(report.scores_of(g.key), width, cap)
        colour = _colour(i)
        ax.bar(lefts[:-1], counts[:-1], width=width, align="edge", color=colour, alpha=0.75,
               edgecolor="white", linewidth=0.6)
        ax.bar(lefts[-1:], counts[-1:], width=width, align="edge", color=colour, alpha=0.75,
               edgecolor="black", linewidth=0.8, hatch="//")
        sd = "" if not math.isfinite(g.sd) else f" ± {g.sd:.0f}"
        ax.axvline(xpos(g.mean), color="black", linestyle="--", linewidth=1.4,
                   label=f"mean {g.mean:.0f}{sd} Pa" + (" (off scale)" if g.mean > cap else ""))
        if g.paper is not None:
            if g.paper.mean is not None:
                ax.axvline(xpos(g.paper.mean), color="grey", linestyle=":", linewidth=1.6,
                           label=f"paper {g.paper.label}: {g.paper.mean:.0f} ± {g.paper.sd:.0f} Pa")
            elif g.paper.best is not None:
                ax.axvline(xpos(g.paper.best), color="grey", linestyle="-.", linewidth=1.4,
                           label=f"paper {g.paper.label}: best {g.paper.best:.0f} Pa")
        ax.set_ylabel("trials")
        ax.set_title(f"{g.key}  (n = {g.n}, best {g.min:.0f} Pa)", fontsize=10, loc="left")
        top = max(int(counts.max()), 1)
        ax.set_ylim(0, top * 1.6)                    # headroom for the legend above the bars
        ax.legend(loc="upper center", fontsize=8, frameon=False, ncols=2)
        ax.yaxis.get_major_locator().set_params(integer=True)
    step = 2 * width if cap / width <= 20 else 4 * width
    ticks = [float(x) for x in np.arange(0, cap - width / 2, step)] + [cap + width / 2.0]
    labels = [f"{t:.0f}" for t in ticks[:-1]] + [f">{cap:.0f}"]
    axes[-1].set_xticks(ticks, labels)
    axes[-1].set_xlim(0, cap + width)
    axes[-1].set_xlabel(f"score σ (Pa), first {report.discard_s:g} s discarded; {width:g} Pa bins")
    fig.suptitle("Comparing agent scores", fontsize=11)
    return fig


def trial_figure(path: str | Path, out: str | Path, discard: float = DISCARD_S, fmt: str | None = None) -> Path:
    """Draw :func:`trial_plot` and write it to ``out`` (``fmt``, else by its suffix); returns ``out``."""
    return _save(trial_plot(path, discard), out, fmt=fmt)


def trial_plot(path: str | Path, discard: float = DISCARD_S) -> Any:
    """One trial: pressure, gripper opening (when the trial has one) and scale weight
    against ``/time``, the first ``discard`` s shaded, the scale's least-squares line
    over the remaining window drawn with its slope and RMSE, σ in the title.

    Raises :class:`squeezelab.episodes.EpisodeError` for a file that is not a trial.
    """
    ep = read_episode(path, gripper=True, extra=(COMMAND_WIDTH,))
    s = sigma(ep.time, ep.pressure, discard)
    fit = scale_fit(ep.scale_time, ep.scale_weight, discard)
    has_opening = ep.qpos is not None
    n_panels = 3 if has_opening else 2
    fig = _figure(7.5, 2.0 + 1.8 * n_panels)
    axes = fig.subplots(n_panels, 1, sharex=True, squeeze=False)[:, 0]
    t = ep.time

    p_rest = ep.attrs.get("p_rest")
    gauge = isinstance(p_rest, (int, float)) and math.isfinite(p_rest)
    ax = axes[0]
    if gauge:
        ax.plot(t, ep.pressure - p_rest, color="#1f77b4", linewidth=1.2, label="pressure")
        ax.set_ylabel("P − P_rest (Pa)")
        sp = ep.attrs.get("setpoint")
        if isinstance(sp, (int, float)) and math.isfinite(sp):
            ax.axhline(sp - p_rest, color="grey", linestyle="--", linewidth=1, label="setpoint")
    else:
        ax.plot(t, ep.pressure / 1000.0, color="#1f77b4", linewidth=1.2, label="pressure")
        ax.set_ylabel("pressure (kPa)")
    ax.legend(loc="best", fontsize=8, frameon=False)

    if has_opening:
        ax = axes[1]
        ax.plot(t, ep.qpos[:, 0], color="#2ca02c", linewidth=1.2, label="measured")
        if COMMAND_WIDTH in ep.extra and len(ep.extra[COMMAND_WIDTH]) == len(t):
            ax.plot(t, ep.extra[COMMAND_WIDTH], color="#2ca02c", linestyle=":", linewidth=1, label="commanded")
        ax.set_ylabel("opening (mm)")
        ax.legend(loc="best", fontsize=8, frameon=False)

    ax = axes[-1]
    ax.plot(ep.scale_time, ep.scale_weight, ".", color="#ff7f0e", markersize=4, label="scale")
    if math.isfinite(fit.slope):
        keep = ep.scale_time >= discard
        tf = np.array([ep.scale_time[keep].min(), ep.scale_time[keep].max()])
        ax.plot(tf, fit.slope * tf + fit.intercept, color="black", linewidth=1.2,
                label=f"fit: {fit.slope:.2f} g/s, RMSE {fit.rmse:.2f} g")
    else:
        ax.text(0.02, 0.85, f"too few scale readings after {discard:g} s for a fit ({fit.n})",
                transform=ax.transAxes, fontsize=8)
    ax.set_ylabel("weight (g)")
    ax.set_xlabel("time (s) since regulation started")
    ax.legend(loc="best", fontsize=8, frameon=False)

    t_lo = min(float(np.nanmin(t)) if len(t) else 0.0,
               float(np.nanmin(ep.scale_time)) if len(ep.scale_time) else 0.0, 0.0)
    for a in axes:
        a.axvspan(t_lo, discard, color="grey", alpha=0.18, linewidth=0)
    axes[0].text(discard, 1.02, f"t < {discard:g} s discarded ", transform=axes[0].get_xaxis_transform(),
                 ha="right", va="bottom", fontsize=7, color="dimgrey")

    status = "" if ep.complete else f", incomplete ({ep.stop_reason})"
    sig = f"{s:.1f} Pa" if math.isfinite(s) else "undefined (too short)"
    fig.suptitle(f"{Path(path).name}: {ep.agent}, stop {ep.stop_reason}{status}; σ = {sig}", fontsize=11)
    return fig
