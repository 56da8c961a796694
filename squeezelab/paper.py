"""Every number of the paper that the code uses, in one place.

*Instrumentation for Better Demonstrations: A Case Study* (Proesmans, Lips,
wyffels); the source is ``/work/shared/paper/*.tex`` and each constant names
the place it comes from.  Scoring (``--reference paper``), ``squeezelab
reproduce``, its report, the simulator's calibration and the figures read
them from here; nothing else writes them down.

The five datasets have ONE set of keys, the ones :func:`squeezelab.scoring.reference_key`
gives a trial from its attributes:

=============  =========================================================
``manual``     five people squeezing the bottle by hand (10 s trials)
``teleop``     the teleoperator on the Gello trigger
``pi``         the PI teacher
``act:teleop`` Π_Teleop, ACT trained on the teleop demonstrations
``act:pi``     Π_PI, ACT trained on the PI demonstrations
=============  =========================================================

This module is pure data: it imports nothing of squeezelab.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperFigures:
    """What the paper reports for one of its five datasets (None: not reported)."""

    label: str
    n: int
    mean: float | None
    sd: float | None
    best: float | None


# ---------------------------------------------------------------------------
# The datasets (section "Data Collection Protocol"; "Agent Comparison")
# ---------------------------------------------------------------------------

MANUAL = "manual"
TELEOP = "teleop"
PI = "pi"
ACT_TELEOP = "act:teleop"
ACT_PI = "act:pi"

#: "The lowest σ achieved was 105" (manual trials), Pa.
BEST_MANUAL_PA = 105.0

DATASETS: dict[str, PaperFigures] = {
    MANUAL: PaperFigures("Manual", 34, None, None, BEST_MANUAL_PA),      # "This resulted in 34 trials."
    TELEOP: PaperFigures("Teleop", 42, 126.0, 58.0, None),               # "126±58 Pa"
    PI: PaperFigures("PI", 42, 30.0, 7.0, None),                         # "30±7 Pa"
    ACT_TELEOP: PaperFigures("Π_Teleop", 32, 144.0, 56.0, None),         # "144±56 Pa"
    ACT_PI: PaperFigures("Π_PI", 32, 93.0, 30.0, None),                  # "93±30 Pa"
}
"""The paper's five datasets: trial count, σ mean ± sd (Pa) or the best σ."""

#: The order the paper lists them in (tables, figures).
ORDER: tuple[str, ...] = (MANUAL, TELEOP, PI, ACT_TELEOP, ACT_PI)

#: "Five people were each given a full bottle, and performed 10 s trials".
MANUAL_PEOPLE = 5
MANUAL_TRIAL_S = 10.0
#: "42 trials were collected, which corresponds to five full bottles" (PI and Teleop).
TRAIN_BOTTLES = 5
#: "four full bottles were squeezed until empty, resulting in 32 trials each".
EVAL_BOTTLES = 4

# ---------------------------------------------------------------------------
# Comparisons ("Agent Comparison")
# ---------------------------------------------------------------------------

#: P[Π_PI better than Π_Teleop], Gaussian: "78 %" (Φ(51/64) = 0.789, truncated).
P_PI_BETTER = 0.78
#: "40 % of the teleoperation demonstrations score better than the best-case manual performance".
TELEOP_BEATS_BEST_MANUAL = 0.40

#: P[A better than B] as the paper states it, keyed by (A, B).
P_BETTER: dict[tuple[str, str], float] = {(ACT_PI, ACT_TELEOP): P_PI_BETTER}
#: Share of A's trials better than B's best, keyed by (A, B).
BEATS_BEST: dict[tuple[str, str], float] = {(TELEOP, MANUAL): TELEOP_BEATS_BEST_MANUAL}

# ---------------------------------------------------------------------------
# The score and its histograms
# ---------------------------------------------------------------------------

#: "The first two seconds of a trial are discarded, to exclude transient effects." (s)
DISCARD_S = 2.0
#: "histograms with a bin width of 25 Pa" (Pa).
HIST_BIN_WIDTH_PA = 25.0
#: "the final histogram bin aggregates all scores over 400" (Pa).
HIST_CAP_PA = 400.0

# ---------------------------------------------------------------------------
# Task characterisation: one typical PI trial, and constant speed
# ---------------------------------------------------------------------------

#: "with a σ of 26 Pa" (the typical PI trial).
PI_TYPICAL_SIGMA_PA = 26.0
#: "the weight curve rises at 1.22 g/s".
PI_FLOW_G_S = 1.22
#: "with a root mean square error (RMSE) of 0.07 g".
PI_FIT_RMSE_G = 0.07
#: "the PI controller settles on a linear squeeze of 0.6 mm/s".
PI_CLOSING_SPEED_MM_S = 0.6
#: "a constant linear speed of 0.6 mm/s from the start ... A similar result was
#: obtained for speeds of 1.1 and 1.25 mm/s".
CONSTANT_SPEEDS_MM_S: tuple[float, ...] = (0.6, 1.1, 1.25)
#: "The RMSE of a linear fit on the scale weight curve increases more than tenfold, to 0.85 g."
CONSTANT_FIT_RMSE_G = 0.85
CONSTANT_RMSE_RATIO = 10.0

# ---------------------------------------------------------------------------
# The protocol ("Data Collection Protocol"); squeezelab.config's defaults are these
# ---------------------------------------------------------------------------

#: "a 15 Hz control loop".
CONTROL_HZ = 15.0
#: "the maximum scale weight S_max of 25 g".
S_MAX_G = 25.0
#: "the minimum gripper opening W_min of 2 cm" (mm).
W_MIN_MM = 20.0
#: "The setpoint is 1.2 kPa above P_rest" (Pa).
SETPOINT_OFFSET_PA = 1200.0
#: "a uniform distribution with a 5 kPa window around ... P_rest" (Pa).
P_INIT_WINDOW_PA = 5000.0
#: "the gripper starts squeezing at 5 mm/s until P_init is reached".
SQUEEZE_SPEED_MM_S = 5.0
#: "We set the chunk size to 10".
ACT_CHUNK = 10

#: Not stated: what S_max at the typical trial's flow implies (25 g at 1.22 g/s ≈ 20 s).
PI_TRIAL_DURATION_S = S_MAX_G / PI_FLOW_G_S
