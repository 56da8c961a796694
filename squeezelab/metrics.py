"""The paper's measures of one trial, shared by the live display, the manifest and `squeezelab score`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from squeezelab.paper import DISCARD_S  # the paper's discard window, 2 s

__all__ = ["DISCARD_S", "LineFit", "RunningStd", "scale_fit", "sigma"]


def sigma(time: np.ndarray, pressure: np.ndarray, discard: float = DISCARD_S) -> float:
    """The score: standard deviation (Pa) of the pressure after the first ``discard`` s of ``/time``.

    Population standard deviation (ddof = 0) over the finite samples in the window: a NaN or
    infinite sample (a dropped reading) is left out, not propagated -- the callers that report
    (``squeezelab score``, :class:`squeezelab.scoring.TrialScore`) count and name them.  NaN when
    fewer than two finite samples remain.
    """
    t = np.asarray(time, dtype=np.float64)
    p = np.asarray(pressure, dtype=np.float64)
    keep = (t >= discard) & np.isfinite(p)
    if keep.sum() < 2:
        return math.nan
    return float(np.std(p[keep]))


@dataclass(frozen=True)
class LineFit:
    slope: float       # g/s
    intercept: float   # g
    rmse: float        # g
    n: int


def scale_fit(time: np.ndarray, grams: np.ndarray, discard: float = DISCARD_S) -> LineFit:
    """Least-squares line through the scale readings after ``discard`` s: flow rate and RMSE."""
    t = np.asarray(time, dtype=np.float64)
    w = np.asarray(grams, dtype=np.float64)
    keep = (t >= discard) & np.isfinite(w)
    if keep.sum() < 3:
        return LineFit(math.nan, math.nan, math.nan, int(keep.sum()))
    t, w = t[keep], w[keep]
    a, b = np.polyfit(t, w, 1)
    rmse = float(np.sqrt(np.mean((w - (a * t + b)) ** 2)))
    return LineFit(float(a), float(b), rmse, int(keep.sum()))


class RunningStd:
    """Welford's running standard deviation (population), for the live display."""

    def __init__(self) -> None:
        self.n = 0
        self.mean = 0.0
        self._m2 = 0.0

    def add(self, x: float) -> None:
        if not math.isfinite(x):
            return
        self.n += 1
        d = x - self.mean
        self.mean += d / self.n
        self._m2 += d * (x - self.mean)

    @property
    def std(self) -> float:
        return math.sqrt(self._m2 / self.n) if self.n >= 2 else math.nan
