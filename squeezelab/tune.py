"""``squeezelab tune``: identify the bottle at its working point, fit a model, set the PI teacher.

The same code runs on the simulated and on the real rig: the experiment is one
trial of the ordinary collection protocol (:class:`~squeezelab.protocols.collect.CollectProtocol`:
grasp, lift, invert, settle, refill check, regulate) whose agent is
:class:`IdentAgent`; everything it learns comes from the trial's file and the
devices' streams, never from the simulator.

The experiment (one trial, at most ``TuneSettings.duration_s`` of regulation, 45 s by default,
after ``TuneSettings.settle_probe_s``, 15 s, resting inverted):

0. **rest** (the protocol's SETTLE, longer): after inverting, the bottle rests unsqueezed while
   the pressure and the scale are recorded -- how ``P_rest`` settles as the liquid drips down to
   the pressure it holds at (:func:`choose_settle` picks ``protocol.settle_s`` from it, and what
   dripped gives the liquid's column over the opening);
1. **quiet** (1 s): the gripper holds still; the pressure noise is measured;
2. **squeeze** at the protocol's squeeze speed to the working point
   ``P_rest + offset`` (the current setpoint offset, 1.2 kPa by default);
3. **relay** (Åström & Hägglund 1984): the closing speed switches between
   ``v_b + h`` and ``v_b - h`` whenever the pressure leaves a hysteresis band
   around the working point.  The bias ``v_b`` follows the mean closing speed
   of each period, the amplitude ``h`` grows or shrinks so that the pressure
   swings a few times the noise;
4. **second level**: the PI law with the gains fitted from the relay (computed
   on line by the agent) holds a second setpoint, chosen from the flow the
   scale showed at the first, so that the two flows bracket the target.

Analysis (:func:`analyse`): a first-order-plus-dead-time model from the
closing speed (mm/s) to the pressure (Pa) is fitted to the relay record by
output error (grid over the time constant and the delay, least squares for the
gain); the PI gains follow Skogestad's SIMC rule (:func:`simc`); the flows at
the two levels (slopes of the scale readings) give a local power law of the
flow against the pressure at the opening, from which the setpoint offset for
the target flow follows, aimed at the median trial of the bottle's remaining
life (the head at rest falls as the bottle empties, but not below the pressure
the liquid drips down to while its column is higher).  The validation's trials
then refine the offset (:func:`refine_offset`).  ``docs/tuning.md`` has the
formulas and the references.

It refuses (:class:`TuneRefused`, one line) when the response cannot be
identified: no response (the working point is not reached), saturation (the
opening at ``W_min``, moves clipped by the safety limits), no oscillation, or
a record too noisy for the fit.

(Over 400 lines: the experiment's agent, its analysis, the rules that turn the fit into
settings and the validation that refines them are one procedure, documented step by step in
docs/tuning.md; split, each part would only be read with the others.)
"""

from __future__ import annotations

import asyncio
import math
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np

from squeezelab.agents.base import Observation, TrialContext
from squeezelab.config import Config
from squeezelab.episodes import AGENT_ACTION, list_episodes, read_episode

#: Phases of the identification trial (``IdentAgent.marks`` keys, in order).
QUIET, SQUEEZE, RELAY, LEVEL2, STOPPED = "quiet", "squeeze", "relay", "level2", "stopped"


#: The time constant that stands for "integrating" (no leak within the experiment).
INTEGRATING_TAU_S = 200.0


class TuneRefused(RuntimeError):
    """The response cannot be identified; the message is one line saying why."""


@dataclass
class TuneSettings:
    """The experiment and the rules (defaults are the documented ones, docs/tuning.md)."""

    target_flow_g_s: float = 1.2          # the paper's 1.22 g/s
    duration_s: float = 45.0              # regulation time of the identification trial (<= 60 s)
    quiet_s: float = 1.0
    squeeze_max_s: float = 15.0           # the working point must be reached within this
    relay_periods: int = 5                # at least this many periods (after the first) ...
    relay_min_s: float = 10.0             # ... and this long (the flow at the first level), or
    relay_share: float = 0.35             # ... this share of the trial's s_max_g dispensed (fast liquids)
    relay_min_share_s: float = 5.0        # ... after at least this long
    relay_fit_min_s: float = 3.0          # ... with this long of record after the first period
    relay_max_s: float = 24.0
    w_margin_mm: float = 3.0              # the experiment stops squeezing this close to W_min
    relay_stuck_s: float = 1.0            # no switch for this long: move the relay's bias
    recentre_after_s: float = 2.5         # flow checks of the relay, this often ...
    recentre_ratio: float = 1.6           # ... more than this x the target: lower the working point
    recentre_max: int = 2
    s_max_g: float = 60.0                 # the identification trial's scale stop (W_min guards small bottles)
    relay_h_max_mm_s: float = 5.0
    hysteresis_noise: float = 2.5         # hysteresis = this x the noise sd (at least 15 Pa)
    amp_low_noise: float = 6.0            # grow h while the swing is below this x the noise ...
    relay_min_period_steps: int = 5       # ... shrink it while a period is shorter than this many steps
    amp_high_pa: float = 350.0            # shrink h while the swing is above this
    level_settle_s: float = 2.0           # second level: flow measured after this
    flow_exponent0: float = 1.5           # assumed Q ~ g^m before two flows are known
    max_offset_pa: float = 8000.0         # no setpoint offset above this (safety of the bottle)
    tauc_over_theta: float = 1.0          # SIMC "tight control": tau_c = theta
    alpha_decades: float = 10.0           # integral back-off this many integral times slow
    refine_rounds: int = 2                # validations that may correct the offset (median flow) ...
    refine_tol: float = 0.1               # ... when it is further than this share from the target
    refine_step: tuple[float, float] = (0.7, 1.4)   # ... (or a trial timed out), by at most these factors;
    refine_min_flow_margin: float = 1.3   # ... every trial fed at least this x s_max / max_duration ...
    refine_median_max: float = 1.15       # ... as far as a median of this x the target allows
    # When validation trials still end off the scale: raise protocol.empty_threshold_pa to the head at
    # rest below which the validation's own flow law gives less than the refinement's floor flow, so
    # the refill check calls a bottle empty once it can no longer fill the scale in time (kept only if
    # it validates better; docs/tuning.md, §5).  False keeps the configured threshold.
    refill_for_flow: bool = True
    min_fit_r2: float = 0.4
    min_swing_noise: float = 3.0          # the relay's swing must reach this x the noise
    # The settling of P_rest after inverting (the drip down to the yield pressure): the
    # identification waits ``settle_probe_s`` inverted and records the rest pressure; the tuned
    # ``protocol.settle_s`` is the first time (never below the configured one, at most
    # ``settle_max_s``) from which P_rest drifts by less than ``settle_tol_pa`` over the next
    # ``settle_horizon_s`` (docs/tuning.md, "The settle time").
    settle_probe_s: float = 15.0
    settle_max_s: float = 15.0
    settle_horizon_s: float = 5.0
    settle_flow_share: float = 0.1        # tolerance: the drift that moves the flow by this share ...
    settle_noise: float = 1.0             # ... but at least this x the pressure noise (sd)


# ---------------------------------------------------------------------------
# The identification agent
# ---------------------------------------------------------------------------


class IdentAgent:
    """The identification experiment as an agent of the collection protocol (see the module doc).

    Its action is the relative gripper move (mm per step, positive opens), as
    every agent's; it goes through :class:`~squeezelab.safety.SafeGripper`."""

    name: ClassVar[str] = "tune"
    privileged: ClassVar[bool] = True
    needs: ClassVar[tuple[str, ...]] = ("pressure", "gripper")
    p_init: str = "rest"

    def __init__(self, offset_pa: float, squeeze_speed_mm_s: float, max_step_mm: float,
                 settings: TuneSettings | None = None, scale_latest: Callable[[], Any] | None = None,
                 s_max_g: float = 25.0) -> None:
        self.s = settings or TuneSettings()
        self.s_max_g = s_max_g
        self.setpoint_offset = offset_pa
        self.squeeze_speed = squeeze_speed_mm_s
        self.max_step = max_step_mm
        self.scale_latest = scale_latest
        self.reset_state()

    def reset_state(self) -> None:
        self.phase = QUIET
        self.marks: dict[str, float] = {}
        self.log_t: list[float] = []
        self.log_p: list[float] = []
        self.log_v: list[float] = []
        self.noise_pa = math.nan
        self.relay_sign = 1
        # The first relay is on-off between holding still and the protocol's squeeze speed:
        # whatever closing speed holds the working point lies between the two.
        self.relay_h = 0.5 * self.squeeze_speed
        self.relay_bias = 0.5 * self.squeeze_speed
        self.switches: list[tuple[float, int]] = []
        self.periods: list[dict[str, float]] = []
        self.h_clipped = False
        self.scale: dict[int, tuple[float, float]] = {}
        self.scale_offset = math.inf       # trial time - rig clock time, from the readings' arrival
        self.last_flip_t = math.nan
        self.online: dict[str, float] = {}
        self.level2_offset = math.nan
        self.pi: Any = None
        self.recentred = 0
        self.last_check_t = -math.inf
        self.relay_offset = self.setpoint_offset

    def attach_scale(self, scale: Any) -> None:
        """Read the scale's latest reading each step (for the flow at the first level)."""
        self.scale_latest = scale.weight.latest

    def reset(self, context: TrialContext) -> None:
        self.reset_state()
        self.ctx = context
        self.ts = context.control_period
        self.p_rest = context.p_rest
        self.sp = context.p_rest + self.setpoint_offset
        self.marks[QUIET] = 0.0
        self.relay_offset = self.setpoint_offset

    # ------------------------------------------------------------------ one step
    def act(self, obs: Observation) -> float:
        t, p = obs.t, obs.pressure
        self._read_scale(t)
        v = 0.0                                     # closing speed, mm/s
        if self.phase != STOPPED and obs.width <= self.ctx.w_min + self.s.w_margin_mm:
            # Out of squeeze: stop the experiment here and let the pressure fall (the analysis
            # uses what was recorded, or refuses).
            self.phase, self.marks[STOPPED] = STOPPED, t
        if self.phase == STOPPED:
            return self._clip(0.05, t, p)
        if self.phase == QUIET:
            if t >= self.s.quiet_s:
                q = np.array(self.log_p)
                self.noise_pa = float(np.std(np.diff(q)) / math.sqrt(2)) if len(q) > 4 else math.nan
                self.phase, self.marks[SQUEEZE] = SQUEEZE, t
        if self.phase == SQUEEZE:
            fast = False
            if t - self.marks[SQUEEZE] >= 1.0 and p > self.p_rest + 0.2 * self.setpoint_offset:
                # A thin liquid already streams far above the target: the working point is lower.
                q = self.flow_between(t - 1.0, t, skip=0.0)
                if math.isfinite(q) and q > self.s.recentre_ratio * self.s.target_flow_g_s:
                    fast = True
                    self._recentre((p - self.p_rest) * (self.s.target_flow_g_s / q) ** (1.0 / self.s.flow_exponent0))
            if t - self.marks[SQUEEZE] > self.s.squeeze_max_s:
                self.phase, self.marks[STOPPED] = STOPPED, t      # no response: the analysis refuses
                return self._clip(0.05, t, p)
            if p >= self.sp or fast:
                self.phase, self.marks[RELAY] = RELAY, t
                self.relay_sign = -1
                self.switches = [(t, -1)]
                self.last_flip_t = t
            else:
                v = self.squeeze_speed
        if self.phase == RELAY:
            v = self._relay(t, p)
        if self.phase == LEVEL2:
            return self._clip(self.pi.act(obs), t, p)
        return self._clip(-v * self.ts, t, p)

    def _clip(self, u: float, t: float, p: float) -> float:
        u = min(max(u, -self.max_step), self.max_step)
        self.log_t.append(t)
        self.log_p.append(p)
        self.log_v.append(-u / self.ts)
        return u

    def _read_scale(self, t: float) -> None:
        if self.scale_latest is None:
            return
        s = self.scale_latest()
        if s is not None and s.seq not in self.scale:
            self.scale[s.seq] = (s.t, float(s.value.grams))
            self.scale_offset = min(self.scale_offset, t - s.t)

    def _band(self) -> float:
        n = self.noise_pa if math.isfinite(self.noise_pa) else 20.0
        return max(15.0, self.s.hysteresis_noise * n)

    def _relay(self, t: float, p: float) -> float:
        s = self.s
        band = self._band()
        flip = (self.relay_sign > 0 and p > self.sp + band) or (self.relay_sign < 0 and p < self.sp - band)
        if flip:
            self.relay_sign = -self.relay_sign
            self.switches.append((t, self.relay_sign))
            self.last_flip_t = t
            # A period ends at each switch to closing (two switches ago the same sign).
            if self.relay_sign > 0 and len(self.switches) >= 3:
                self._period_done(t)
        elif t - self.last_flip_t > s.relay_stuck_s:
            # Stuck on one side: the bias is too far from the closing speed that holds the
            # working point (a fast liquid needs a fast squeeze); move it by half the amplitude.
            self.relay_bias += self.relay_sign * 0.5 * self.relay_h
            self.last_flip_t = t
        relay_t = t - self.marks[RELAY]
        if self.recentred < s.recentre_max and relay_t >= s.recentre_after_s \
                and t - self.last_check_t >= s.recentre_after_s:
            # Far more flow than the target at this working point (a thin liquid): move the
            # working point down towards the target flow and start the relay again.
            self.last_check_t = t
            q = self.flow_between(t - s.recentre_after_s, t, skip=0.5)
            if math.isfinite(q) and q > s.recentre_ratio * s.target_flow_g_s:
                self._recentre(self.relay_offset * (s.target_flow_g_s / q) ** (1.0 / s.flow_exponent0))
                self.marks[RELAY] = t
                self.periods.clear()
                self.switches = [(t, self.relay_sign)]
                return self.relay_bias + self.relay_sign * self.relay_h
        fit_s = t - self.periods[0]["t1"] if self.periods else 0.0
        enough = len(self.periods) >= s.relay_periods + 1 and fit_s >= s.relay_fit_min_s and (
            relay_t >= s.relay_min_s
            or (relay_t >= s.relay_min_share_s and self.grams() >= s.relay_share * self.s_max_g))
        if enough or relay_t >= s.relay_max_s:
            self._start_level2(t)
            return self.relay_bias
        return self.relay_bias + self.relay_sign * self.relay_h

    def _recentre(self, offset: float) -> None:
        self.recentred += 1
        self.relay_offset = float(max(offset, 0.25 * self.relay_offset, 4.0 * self._noise()))
        self.sp = self.p_rest + self.relay_offset

    def _noise(self) -> float:
        return self.noise_pa if math.isfinite(self.noise_pa) else 20.0

    def _grow(self, t: float) -> None:
        h = min(self.relay_h * 1.5, self.s.relay_h_max_mm_s)
        if h == self.relay_h:
            self.h_clipped = True
        self.relay_h = h
        self.last_flip_t = t                            # restart the watchdog

    def _period_done(self, t: float) -> None:
        (t0, _), (t1, _), (t2, _) = self.switches[-3:]
        t_close, t_open = t1 - t0, t2 - t1
        i0 = int(np.searchsorted(self.log_t, t0))
        seg = np.array(self.log_p[i0:]) if i0 < len(self.log_p) else np.array([np.nan])
        amp = float((np.nanmax(seg) - np.nanmin(seg)) / 2.0) if len(seg) else math.nan
        period = {"t0": t0, "t1": t2, "period": t2 - t0, "amp": amp, "h": self.relay_h, "bias": self.relay_bias,
                  "duty": t_close / max(t2 - t0, 1e-9), "t_close": t_close, "t_open": t_open, "band": self._band()}
        self.periods.append(period)
        # Bias: towards the mean closing speed of the period, the one that holds the working point
        # (half way each period: a period is only a few samples, its duty is coarse).
        self.relay_bias += 0.5 * self.relay_h * (2.0 * period["duty"] - 1.0)
        n = self._noise()
        if period["period"] < self.s.relay_min_period_steps * self.ts or amp > self.s.amp_high_pa:
            self.relay_h /= 1.5          # too fast to resolve at the control rate, or too large a swing
        elif amp < self.s.amp_low_noise * n:
            self._grow(t)

    def _start_level2(self, t: float) -> None:
        """Fit on line, set the PI law with those gains, go to the second setpoint."""
        from squeezelab.agents.pi import PIAgent

        self.phase, self.marks[LEVEL2] = LEVEL2, t
        t_arr, p_arr, v_arr = np.array(self.log_t), np.array(self.log_p), np.array(self.log_v)
        start = self.periods[0]["t1"] if self.periods else self.marks[RELAY]
        keep = (t_arr >= start) & (t_arr <= t)
        gains = None
        # On line: the integrating model of the relay periods (the leak needs both levels' flows).
        slope, theta = relay_ipdt(self.periods[1:])
        if math.isfinite(slope) and slope > 0:
            try:
                fit = fit_fopdt(v_arr[keep], p_arr[keep], self.ts, taus=[INTEGRATING_TAU_S])
                model = Model(slope * INTEGRATING_TAU_S, INTEGRATING_TAU_S, max(theta, 0.5 * self.ts), slope,
                              fit.r2, fit.residual_pa, fit.delay_steps)
                gains = simc(model, self.ts, self.s)
                self.online = {**asdict(model), **gains}
            except TuneRefused:
                pass
        if gains is None:
            # No model: a soft, fixed pair just to hold the second level; the analysis refuses
            # afterwards anyway (no oscillation or no excitation).
            gains = {"kp": 1e-4, "ki": 2e-4, "alpha": 0.99}
        q1 = self.flow_between(start, t)
        off0 = self.relay_offset
        if math.isfinite(q1) and q1 > 0.02:
            off2 = off0 * (self.s.target_flow_g_s / q1) ** (1.0 / self.s.flow_exponent0)
        else:
            off2 = 2.0 * off0
        off2 = float(min(max(off2, 0.4 * off0), 2.5 * off0, self.s.max_offset_pa))
        if abs(off2 - off0) < 0.15 * off0:       # the two levels must differ to fit a slope
            off2 = off0 * (1.25 if q1 < self.s.target_flow_g_s else 0.8)
        self.level2_offset = off2
        pi = PIAgent(gains["kp"], gains["ki"], gains["alpha"], off2)
        pi.reset(self.ctx)
        pi.integral = -self.relay_bias * self.ts      # bumpless: start from the closing speed that held
        self.pi = pi

    def grams(self) -> float:
        """The scale's latest reading (g since the tare), 0 before any."""
        if not self.scale:
            return 0.0
        return self.scale[max(self.scale)][1]

    def flow_between(self, t0: float, t1: float, skip: float = 0.5) -> float:
        """Slope (g/s) of the scale readings that arrived between ``t0`` and ``t1`` (trial time)."""
        if not self.scale or not self.log_t:
            return math.nan
        # The scale's times are the rig clock's; trial time = clock - (clock at t = 0).
        samples = sorted(self.scale.values())
        ts = np.array([a for a, _ in samples])
        gs = np.array([b for _, b in samples])
        tt = ts + self.scale_offset
        k = (tt >= t0 + skip) & (tt <= t1)
        if k.sum() < 3:
            return math.nan
        return float(np.polyfit(tt[k], gs[k], 1)[0])


# ---------------------------------------------------------------------------
# Model and rule
# ---------------------------------------------------------------------------


@dataclass
class Model:
    """First order plus dead time from the closing speed v (mm/s) to the pressure P (Pa):
    ``tau dP/dt = -P + K v(t - theta)`` around the working point."""

    gain_pa_per_mm_s: float      # K
    tau_s: float
    theta_s: float
    slope_pa_s_per_mm_s: float   # K / tau: the integrating part (what a long tau leaves)
    r2: float
    residual_pa: float
    delay_steps: int


def _horizon_fit(v: np.ndarray, p: np.ndarray, a: float, d: int, horizon: int) -> tuple[float, float, np.ndarray]:
    """Multi-step prediction error for ``x[k+1] = a x[k] + b v[k-d] + c``: from every measured
    ``p[k]``, the model's predictions 1 .. ``horizon`` steps ahead, least squares for (b, c).

    Returns (sse, sst, (b, c)); ``sst`` is the error of holding ``p[k]`` over the same horizons."""
    n = len(p)
    u = np.concatenate([np.full(d, v[0]), v[: n - d]]) if d else v
    m = n - horizon
    uj = np.zeros(m)            # sum_i a^(j-1-i) u[k+i]
    sj = np.zeros(m)            # sum_i a^(j-1-i)
    aj = 1.0
    rows_y, rows_u, rows_s = [], [], []
    base = p[:m]
    for j in range(1, horizon + 1):
        uj = a * uj + u[j - 1: j - 1 + m]
        sj = a * sj + 1.0
        aj *= a
        rows_y.append(p[j: j + m] - aj * base)
        rows_u.append(uj.copy())
        rows_s.append(sj.copy())
    y = np.concatenate(rows_y)
    X = np.column_stack([np.concatenate(rows_u), np.concatenate(rows_s)])
    theta, *_ = np.linalg.lstsq(X, y, rcond=None)
    sse = float(np.sum((y - X @ theta) ** 2))
    sst = float(sum(np.sum((p[j: j + m] - base) ** 2) for j in range(1, horizon + 1)))
    return sse, sst, theta


def fit_fopdt(v: np.ndarray, p: np.ndarray, ts: float, max_delay_steps: int = 6, horizon_s: float = 0.7,
              taus: Any = None) -> Model:
    """Fit :class:`Model` to a record sampled every ``ts`` (v: closing speed, p: pressure).

    Multi-step prediction error over ``horizon_s`` (the model predicts from each measured
    pressure up to that far ahead): long enough that the sensor noise does not dominate, short
    enough that slow disturbances (flow fluctuations, air pockets) do not accumulate as they do
    in a pure simulation of an integrating plant.  A grid over the time constant and whole-step
    delays; least squares for the gain and the offset.  ``r2`` is the share of the horizon's
    change that the model predicts (1 - SSE / SSE of holding the last value)."""
    v = np.asarray(v, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    ok = np.isfinite(v) & np.isfinite(p)
    v, p = v[ok], p[ok]
    horizon = max(2, int(round(horizon_s / ts)))
    if len(p) < 30 or np.std(v) < 1e-6:
        raise TuneRefused("no excitation: too few steps or a constant input to fit a model")
    best: tuple[float, float, float, int, np.ndarray] | None = None
    for tau in (np.geomspace(0.1, INTEGRATING_TAU_S, 48) if taus is None else taus):
        a = math.exp(-ts / tau)
        for d in range(max_delay_steps + 1):
            sse, sst, th = _horizon_fit(v, p, a, d, horizon)
            if best is None or sse < best[0]:
                best = (sse, sst, float(tau), d, th)
    assert best is not None
    sse, sst, tau, d, th = best
    a = math.exp(-ts / tau)
    b = float(th[0])
    gain = b / (1.0 - a)
    r2 = 1.0 - sse / sst if sst > 0 else 0.0
    n_pred = (len(p) - horizon) * horizon
    # Dead time: the fit's whole steps, plus half a sample for the hold and half a sample for
    # the sampling of the measurement (the discrete PI's own delay).
    return Model(gain_pa_per_mm_s=gain, tau_s=tau, theta_s=(d + 1.0) * ts,
                 slope_pa_s_per_mm_s=b / ts, r2=float(r2), residual_pa=math.sqrt(sse / max(n_pred, 1)),
                 delay_steps=d)


def relay_ipdt(periods: list[dict[str, float]]) -> tuple[float, float]:
    """The integrating slope k' (Pa/s per mm/s) and the dead time (s) from relay periods
    (Åström & Hägglund): on an integrating plant the pressure ramps at k' (v - v0) each half
    period, so rise rate + fall rate = 2 k' h whatever the bias error, ``(2a/t_close + 2a/t_open)
    = 2 k' h``; it overshoots the hysteresis band ε by the ramp over the dead time,
    ``a = ε + k' h θ`` (a per-period median; the loop's sampling is part of the dead time)."""
    ks, ths = [], []
    for q in periods:
        a, h, tc, to = q["amp"], q["h"], q["t_close"], q["t_open"]
        if not (a > 0 and h > 0 and tc > 0 and to > 0):
            continue
        k = a * (1.0 / tc + 1.0 / to) / h
        ks.append(k)
        ths.append(max(a - q["band"], 0.0) / (k * h))
    if not ks:
        return math.nan, math.nan
    return float(np.median(ks)), float(max(np.median(ths), 1e-3))


def simc(model: Model, ts: float, s: TuneSettings | None = None) -> dict[str, float]:
    """PI gains after Skogestad's SIMC rule (2003), in the paper's discrete law.

    ``Kc = tau / (K (tau_c + theta))``, ``tau_I = min(tau, 4 (tau_c + theta))``,
    ``tau_c = theta`` (tight control).  The PI teacher's ``u`` is the relative
    opening move per step (positive opens) and the plant's input the closing
    speed ``v = -u / Ts``, so ``Kp = Kc Ts`` and ``Ki = Kc Ts / tau_I``; the
    back-off ``alpha = exp(-Ts / (10 tau_I))`` forgets the integral ten
    integral times slower than it acts."""
    s = s or TuneSettings()
    if not (model.gain_pa_per_mm_s > 0 and model.slope_pa_s_per_mm_s > 0):
        raise TuneRefused(f"wrong-signed response: closing the gripper gave {model.gain_pa_per_mm_s:.3g} Pa per mm/s")
    tauc = s.tauc_over_theta * model.theta_s
    kc = model.tau_s / (model.gain_pa_per_mm_s * (tauc + model.theta_s))      # (mm/s) / Pa
    ti = min(model.tau_s, 4.0 * (tauc + model.theta_s))
    kp = kc * ts
    ki = kp / ti
    alpha = math.exp(-ts / (s.alpha_decades * ti))
    return {"kp": float(kp), "ki": float(ki), "alpha": float(alpha), "kc_mm_s_pa": float(kc), "ti_s": float(ti),
            "tauc_s": float(tauc)}


# ---------------------------------------------------------------------------
# The settling of the rest pressure after inverting
# ---------------------------------------------------------------------------


@dataclass
class SettleChoice:
    """The settle time chosen from the rest pressure recorded after inverting (:func:`choose_settle`)."""

    settle_s: float          # the tuned protocol.settle_s
    p_rest: float            # the rest pressure read there (mean over the protocol's average_s), Pa
    drift_pa: float          # how far it still moves over the next horizon (the rule's measure), Pa
    tol_pa: float            # the tolerance the rule applied, Pa
    peak_pa: float           # the highest rest pressure of the record (moving mean), Pa
    end_pa: float            # the rest pressure at the end of the record, Pa
    capped: bool             # no time within the bound met the tolerance: settle_s is the bound
    record_s: float          # length of the record, s


def _mean_in(t: np.ndarray, p: np.ndarray, t0: float, t1: float) -> float:
    k = (t >= t0) & (t <= t1)
    return float(np.mean(p[k])) if k.any() else math.nan


def _slope_in(t: np.ndarray, p: np.ndarray, t0: float, t1: float) -> float:
    k = (t >= t0) & (t <= t1)
    if k.sum() < 4 or np.ptp(t[k]) <= 0:
        return 0.0
    return float(np.polyfit(t[k], p[k], 1)[0])


def settle_drift(t: np.ndarray, p: np.ndarray, at: float, horizon_s: float, average_s: float) -> float:
    """How far the rest pressure read at ``at`` (mean over ``average_s``) still moves within the
    next ``horizon_s``: the largest deviation of the later ``average_s`` means from it, over the part
    of the horizon the record covers; beyond the record's end the pressure is carried on at the
    slope of its last 3 s (at most ``horizon_s``)."""
    t_end = float(t[-1])
    p0 = _mean_in(t, p, at, at + average_s)
    step = 0.5 * average_s
    dev = 0.0
    last = min(at + horizon_s, t_end - average_s)
    for a in np.arange(at + step, last + 1e-9, step):
        dev = max(dev, abs(_mean_in(t, p, a, a + average_s) - p0))
    beyond = at + horizon_s - max(last, at)
    if beyond > 1e-9:
        p_last = _mean_in(t, p, max(last, at), max(last, at) + average_s)
        slope = _slope_in(t, p, t_end - min(3.0, horizon_s), t_end)
        dev = max(dev, abs(p_last + slope * beyond - p0))
    return float(dev)


def choose_settle(t: Any, p: Any, tol_pa: float, *, s_min: float, s_max: float, horizon_s: float = 5.0,
                  average_s: float = 0.5, step_s: float = 0.25) -> SettleChoice:
    """The settle time: the first ``S`` in ``[s_min, s_max]`` (a ``step_s`` grid) from which the rest
    pressure, read as the protocol reads it (mean over ``average_s`` from ``S``), moves by less than
    ``tol_pa`` over the next ``horizon_s`` (:func:`settle_drift`); ``s_max`` when none does.

    ``t`` counts from the end of the arm's inverting move (where ``protocol.settle_s`` starts),
    ``p`` the pressure readings then, while the bottle rests inverted and unsqueezed."""
    t = np.asarray(t, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    ok = np.isfinite(t) & np.isfinite(p)
    t, p = t[ok], p[ok]
    s_max = max(s_max, s_min)
    if len(t) < 10 or t[-1] < s_min + average_s:
        p0 = _mean_in(t, p, t[-1] - average_s, t[-1]) if len(t) else math.nan
        return SettleChoice(s_min, p0, math.nan, tol_pa, p0, p0, False, float(t[-1]) if len(t) else 0.0)
    t_end = float(t[-1])
    chosen, drift, capped = s_max, math.nan, True
    for s_ in np.arange(s_min, s_max + 1e-9, step_s):
        if s_ + average_s > t_end:
            break
        d = settle_drift(t, p, float(s_), horizon_s, average_s)
        if d <= tol_pa:
            chosen, drift, capped = float(s_), d, False
            break
    read_at = min(chosen, t_end - average_s)
    if capped:
        drift = settle_drift(t, p, read_at, horizon_s, average_s)
    means = [_mean_in(t, p, a, a + average_s) for a in np.arange(float(t[0]), t_end - average_s + 1e-9,
                                                                    0.5 * average_s)]
    return SettleChoice(settle_s=float(round(chosen, 2)), p_rest=_mean_in(t, p, read_at, read_at + average_s),
                        drift_pa=float(drift), tol_pa=float(tol_pa), peak_pa=float(np.nanmax(means)),
                        end_pa=_mean_in(t, p, t_end - average_s, t_end), capped=capped, record_s=t_end)


# ---------------------------------------------------------------------------
# Analysis of the identification trial
# ---------------------------------------------------------------------------


@dataclass
class Identification:
    model: Model
    gains: dict[str, float]
    noise_pa: float
    p_rest: float
    p_upright: float
    head_pa: float               # P_rest - P_upright: the liquid's head at rest
    levels: list[dict[str, float]]   # per level: offset (Pa over P_rest), gauge (Pa over P_upright), flow g/s
    flow_exponent: float
    setpoint_offset_pa: float
    relay: dict[str, float]
    rig_seconds: float
    file: str = ""
    notes: list[str] = field(default_factory=list)
    settle: SettleChoice | None = None       # the settle time chosen from the rest pressure's record
    probe_s: float = 0.0                      # how long the bottle rested inverted for that record (s)
    column_pa: float = math.nan               # the liquid's column over the opening (P_rest + drip / C)
    head_mid_pa: float = math.nan             # the head the offset aims at (the median trial's)


def _scale_slope(t: np.ndarray, g: np.ndarray, t0: float, t1: float) -> float:
    k = (t >= t0) & (t <= t1) & np.isfinite(g)
    if k.sum() < 4:
        return math.nan
    return float(np.polyfit(t[k], g[k], 1)[0])


def analyse(ep: Any, agent: IdentAgent, cfg: Config, s: TuneSettings,
            settle_trace: tuple[np.ndarray, np.ndarray] | None = None,
            drip: tuple[np.ndarray, np.ndarray] | None = None) -> Identification:
    """Everything the tune prints, from the identification trial's file (and the agent's phase marks);
    ``settle_trace`` is the rest pressure recorded after inverting (time since the inverting move
    ended, pressure), from which the settle time is chosen; ``drip`` the scale meanwhile (same
    times, grams since before inverting): what dripped while P_rest settled."""
    a = ep.attrs
    ts = 1.0 / float(a.get("rate_hz", cfg.protocol.rate_hz))
    p_rest, p_up = float(a["p_rest"]), float(a.get("p_upright", math.nan))
    head = p_rest - p_up
    reason = ep.stop_reason
    t, p = ep.time, ep.pressure
    marks = agent.marks
    w_min = cfg.safety.w_min_mm
    if reason in ("fault", "interrupted"):
        raise TuneRefused(f"the identification trial ended as {reason}: {a.get('fault', '') or 'see the log'}")
    if ep.qpos is None or ep.action is None:
        raise TuneRefused("the identification trial has no gripper record")
    width = ep.qpos[:, 0].astype(np.float64)
    if RELAY not in marks:
        rise = float(np.nanmax(p) - p_rest) if len(p) else math.nan
        if reason == "w_min" or np.nanmin(width) <= w_min + s.w_margin_mm + 0.05:
            raise TuneRefused(f"saturation: the opening reached W_min ({w_min:g} mm) before the working point "
                              f"(the pressure rose {rise:.0f} of {agent.setpoint_offset:.0f} Pa)")
        why = f"within {s.squeeze_max_s:g} s"
        raise TuneRefused(
            f"no response: the pressure rose {rise:.0f} Pa of the {agent.setpoint_offset:.0f} Pa asked while the "
            f"opening closed from {width[0]:.1f} to {np.nanmin(width):.1f} mm ({why})")
    if reason == "w_min" or np.nanmin(width) <= w_min + 0.5:
        raise TuneRefused(f"saturation: the opening reached W_min ({w_min:g} mm) during the identification")
    t_end = marks.get(STOPPED, float(t[-1]) if len(t) else 0.0)
    if not (math.isfinite(agent.noise_pa)):
        raise TuneRefused("too noisy: no pressure readings to measure the noise")
    if agent.noise_pa > 0.1 * agent.setpoint_offset:
        raise TuneRefused(f"too noisy: pressure noise {agent.noise_pa:.0f} Pa against a working point "
                          f"{agent.setpoint_offset:.0f} Pa above P_rest")
    periods = agent.periods
    if len(periods) < 3:
        raise TuneRefused(f"no oscillation: {len(periods)} relay period(s) in {s.relay_max_s:g} s"
                          + (" at the largest relay amplitude" if agent.h_clipped else ""))
    if LEVEL2 not in marks:
        if STOPPED in marks:
            raise TuneRefused(f"saturation: the opening came within {s.w_margin_mm:g} mm of W_min during the relay "
                              f"(the bottle gives too little volume for the flow at the working point)")
        raise TuneRefused("the identification trial ended before its second level (scale or timeout too soon)")
    # Safety limits: moves clipped by SafeGripper mean the experiment was not the one planned.
    asked = ep.extra.get(AGENT_ACTION)
    applied = ep.action[:, 0].astype(np.float64)
    relay_k = (t >= marks[RELAY]) & (t < marks[LEVEL2])
    if asked is not None:
        clipped = np.abs(asked[:, 0] - applied) > 1e-6
        if clipped[relay_k].mean() > 0.1:
            raise TuneRefused(f"saturation: {100 * clipped[relay_k].mean():.0f} % of the relay's moves were "
                              f"clipped by the safety limits")
    v = -applied / ts
    fit_k = (t >= periods[0]["t1"]) & (t < marks[LEVEL2])
    # How well a first order plus dead time explains the record (free time constant): the check
    # that the response is identifiable at all.
    fast = fit_fopdt(v[fit_k], p[fit_k], ts)
    amps = np.array([q["amp"] for q in periods[1:]])
    if np.median(amps) < s.min_swing_noise * agent.noise_pa:
        raise TuneRefused(f"too noisy: the relay's swing ±{np.median(amps):.0f} Pa is under {s.min_swing_noise:g}x "
                          f"the pressure noise ({agent.noise_pa:.0f} Pa) at a relay of ±{agent.relay_h:.1f} mm/s")
    if fast.r2 < s.min_fit_r2:
        raise TuneRefused(f"too noisy: the model predicts {100 * fast.r2:.0f} % of the relay's pressure changes "
                          f"(noise {agent.noise_pa:.0f} Pa, swing ±{np.median(amps):.0f} Pa); "
                          f"needs {100 * s.min_fit_r2:.0f} %")
    # Flows at the two levels (the scale lags the stream: skip its first second).
    st, sw = ep.scale_time, ep.scale_weight
    levels = []
    for name, t0, t1, off in ((RELAY, periods[0]["t1"], marks[LEVEL2], agent.relay_offset),
                              (LEVEL2, marks[LEVEL2] + s.level_settle_s, t_end, agent.level2_offset)):
        k = (t >= t0) & (t <= t1)
        q = _scale_slope(st, sw, t0 + 0.5, t1)
        levels.append({"offset_pa": off, "mean_offset_pa": float(np.mean(p[k]) - p_rest) if k.any() else math.nan,
                       "gauge_pa": float(np.mean(p[k]) - p_up) if k.any() else math.nan, "flow_g_s": q,
                       "t0": t0, "t1": t1})
    target = s.target_flow_g_s
    (g1, q1), (g2, q2) = [(lv["gauge_pa"], lv["flow_g_s"]) for lv in levels]
    notes: list[str] = []
    m = s.flow_exponent0
    if all(math.isfinite(x) and x > 0 for x in (g1, q1, g2, q2)) and abs(math.log(g2 / g1)) > 0.05:
        m_fit = math.log(q2 / q1) / math.log(g2 / g1)
        if 0.5 <= m_fit <= 5.0:
            m = m_fit
        elif m_fit > 0:
            # A steep law (a yield stress: the two levels close together in pressure, far apart in
            # flow) or a flat one: the nearer bound, not the Newtonian-ish default.
            m = 5.0 if m_fit > 5.0 else 0.5
            notes.append(f"flow exponent {m_fit:.2f} out of range; {m:g} taken")
        else:
            notes.append(f"flow exponent {m_fit:.2f} out of range; {m:g} assumed")
    # The leak: at the working point the squeeze's volume rate balances the outflow,
    # (dV/dd) v0 = Q0, and the outflow grows with the pressure by Q' = dQ/dP, so the static gain
    # from the closing speed is K = (dV/dd) / Q' = Q0 / (v0 Q') and the time constant tau = K / k',
    # k' the integrating slope the relay identified (the relay alone excites too narrow a band
    # to tell a leak from a lag).
    v0 = float(np.mean(v[fit_k]))
    dq = math.nan
    if all(math.isfinite(x) for x in (g1, q1, g2, q2)) and abs(g2 - g1) > 50.0:
        dq = (q2 - q1) / (g2 - g1)
    if not (math.isfinite(dq) and dq > 0) and math.isfinite(q1) and q1 > 0 and g1 > 0:
        dq = m * q1 / g1
        notes.append(f"flow slope from the exponent {m:.2f}")
    slope, theta = relay_ipdt(periods[1:])
    if not (math.isfinite(slope) and slope > 0):
        raise TuneRefused("no response: the relay's pressure did not ramp with the closing speed")
    tau = INTEGRATING_TAU_S
    if math.isfinite(dq) and dq > 0 and v0 > 0 and math.isfinite(q1) and q1 > 0:
        tau = float(min(max(q1 / (v0 * dq) / slope, 0.1), INTEGRATING_TAU_S))
    else:
        notes.append("no leak identified: integrating model")
    # A discrete controller adds at least half a period of delay; the relay's peaks, read at the
    # control rate, can make the measured dead time shorter than that.
    theta = max(theta, 0.5 * ts)
    model = Model(gain_pa_per_mm_s=slope * tau, tau_s=tau, theta_s=theta, slope_pa_s_per_mm_s=slope,
                  r2=fast.r2, residual_pa=fast.residual_pa, delay_steps=fast.delay_steps)
    gains = simc(model, ts, s)
    if gains["kp"] * agent.noise_pa > 0.5 * cfg.safety.max_step_mm:
        raise TuneRefused(f"too noisy: the tuned gain would move the gripper {gains['kp'] * agent.noise_pa:.2f} mm "
                          f"per step on the noise alone")
    flows = [(g, q) for g, q in ((g1, q1), (g2, q2)) if math.isfinite(q) and q > 0 and math.isfinite(g) and g > 0]
    if not flows:
        raise TuneRefused("no flow: the scale did not see the liquid at either level")
    g_ref, q_ref = min(flows, key=lambda gq: abs(math.log(gq[1] / target)))
    g_star = g_ref * (target / q_ref) ** (1.0 / m)
    # The settle time: P_rest enters the setpoint one to one, and a change dP of the pressure at
    # the opening moves the flow by m dP / g*; wait until P_rest drifts by less than what moves the
    # flow by settle_flow_share (but at least the sensor's noise) over the next few seconds.
    settle, probe_s = None, 0.0
    if settle_trace is not None and len(settle_trace[0]) >= 10:
        tol = max(s.settle_noise * agent.noise_pa, s.settle_flow_share * g_star / m)
        s_min = cfg.protocol.settle_s
        settle = choose_settle(settle_trace[0], settle_trace[1], tol, s_min=s_min,
                               s_max=max(min(s.settle_max_s, s.settle_probe_s), s_min),
                               horizon_s=s.settle_horizon_s, average_s=cfg.protocol.average_s)
        probe_s = float(settle_trace[0][-1])
        if math.isfinite(settle.p_rest) and math.isfinite(p_up):
            head = settle.p_rest - p_up
        if settle.capped:
            notes.append(f"P_rest still moves {settle.drift_pa:.0f} Pa within {s.settle_horizon_s:g} s at the "
                         f"{settle.settle_s:g} s bound (tolerance {settle.tol_pa:.0f} Pa)")
    # Aim at the middle of the bottle's remaining life.  The liquid's column over the opening falls
    # from its height now to the refill check's threshold as the bottle empties; P_rest follows it
    # where it is below the pressure the liquid drips down to, and stays at that pressure above it.
    # The column is P_rest plus what dripped while it settled, carried to a pressure by the bottle's
    # compliance (the relay's k' = (dV/dd) / C and the working point's balance (dV/dd) v0 = Q0 give
    # C = Q0 / (v0 k'), in g/Pa from the scale): the median trial's head is the smaller of the
    # column's middle and P_rest now.
    column, drip_g = head, math.nan
    if drip is not None and settle is not None and math.isfinite(head):
        drip_g = _mean_in(drip[0], drip[1], settle.settle_s, settle.settle_s + cfg.protocol.average_s)
        c_g_pa = q1 / (v0 * slope) if math.isfinite(q1) and q1 > 0 and v0 > 0 else math.nan
        if math.isfinite(drip_g) and math.isfinite(c_g_pa) and c_g_pa > 0 and drip_g > 0:
            column = head + drip_g / c_g_pa
    h_mid = min(0.5 * (column + cfg.protocol.empty_threshold_pa), head) if math.isfinite(head) else 0.0
    if column > head:
        notes.append(f"{drip_g:.1f} g dripped while P_rest settled: the column is {column:.0f} Pa, P_rest "
                     f"{head:.0f} Pa over P_upright; the median trial's head is taken as {h_mid:.0f} Pa")
    off = g_star - h_mid
    if off > s.max_offset_pa:
        notes.append(f"the target flow needs {off:.0f} Pa over P_rest; capped at {s.max_offset_pa:.0f} Pa")
        off = s.max_offset_pa
    if off < 4.0 * agent.noise_pa:
        notes.append(f"the target flow needs only {off:.0f} Pa over P_rest; raised to 4x the noise")
        off = 4.0 * agent.noise_pa
    relay = {"periods": float(len(periods)), "period_s": float(np.median([q["period"] for q in periods[1:]])),
             "amp_pa": float(np.median(amps)), "h_mm_s": float(periods[-1]["h"]),
             "bias_mm_s": float(agent.relay_bias), "band_pa": agent._band()}
    return Identification(model=model, gains=gains, noise_pa=float(agent.noise_pa), p_rest=p_rest, p_upright=p_up,
                          head_pa=head, levels=levels, flow_exponent=float(m), setpoint_offset_pa=float(off),
                          relay=relay, rig_seconds=float(t[-1] - t[0]) if len(t) else 0.0,
                          file=str(ep.path), notes=notes, settle=settle, probe_s=probe_s,
                          column_pa=float(column), head_mid_pa=float(h_mid))


# ---------------------------------------------------------------------------
# The whole procedure
# ---------------------------------------------------------------------------


def tune_run_config(cfg: Config, s: TuneSettings) -> Config:
    """The config of the identification trial: the rig as it is, the trial's stops set for the experiment."""
    data = cfg.model_dump()
    data["protocol"]["max_duration_s"] = min(s.duration_s, 60.0)
    data["protocol"]["s_max_g"] = s.s_max_g
    out = _validated(data)
    out._source = cfg.source
    return out


def _settle_probe_protocol(probe_s: float, sink: dict[str, Any]) -> type:
    """The collection protocol whose SETTLE state rests ``probe_s`` (plus the protocol's
    ``average_s``) and records the pressure meanwhile into ``sink["trace"]``: (time since the
    inverting move ended, pressure).  P_rest is then read as the protocol reads it, from the
    last ``average_s``."""
    from squeezelab.protocols.collect import CollectProtocol, State

    def grams(rig: Any) -> tuple[float, float]:
        w = rig.scale.weight.latest()
        return (float(w.t), float(w.value.grams)) if w is not None else (math.nan, math.nan)

    class SettleProbeProtocol(CollectProtocol):
        async def invert(self) -> State:
            sink.setdefault("scale_before", grams(self.rig)[1])     # what the pan held before the drip
            return await super().invert()

        async def settle(self) -> State:
            stream = self.rig.pressure.pressure
            stream.drain()
            t0 = self.clock.now()
            ts: list[float] = []
            ps: list[float] = []
            scale: list[tuple[float, float]] = []
            total = probe_s + self.p.average_s
            while self.clock.now() - t0 < total:
                await self.clock.sleep(min(0.1, max(total - (self.clock.now() - t0), 1e-3)))
                for smp in stream.drain():
                    ts.append(smp.t - t0)
                    ps.append(float(smp.value))
                ws, g = grams(self.rig)
                scale.append((ws - t0, g))
            t_arr, p_arr = np.array(ts), np.array(ps)
            sink.setdefault("trace", (t_arr, p_arr))        # the first inversion of the run
            sink.setdefault("scale", np.array(scale).reshape(-1, 2))
            k = t_arr >= probe_s
            self.p_inverted = float(np.mean(p_arr[k])) if k.any() else math.nan
            return State.REFILL_CHECK

    return SettleProbeProtocol


def identify(cfg: Config, workdir: Path, s: TuneSettings | None = None, console: Any = None) -> Identification:
    """Run the identification trial on the rig the config describes and analyse it.

    The trial is the collection protocol's, except that after inverting the bottle rests
    ``s.settle_probe_s`` while the rest pressure is recorded (the settle time's rule)."""
    from squeezelab.session import run_protocol

    s = s or TuneSettings()
    run_cfg = tune_run_config(cfg, s)
    agent = IdentAgent(cfg.agents.pi.setpoint_offset_pa, cfg.protocol.squeeze_speed_mm_s, cfg.safety.max_step_mm, s,
                       s_max_g=cfg.protocol.s_max_g)
    folder = workdir / "identify"
    sink: dict[str, Any] = {}
    probe_s = max(s.settle_probe_s, cfg.protocol.settle_s)
    proto_cls = _settle_probe_protocol(probe_s, sink)

    def make(rig: Any, dataset: Any, control: Any, rseed: int) -> Any:
        return proto_cls(run_cfg, rig, agent, dataset, trials=1, bottles=1, control=control, seed=rseed,
                         agent_attrs={"tune": "identification", "tune_settle_probe_s": probe_s})

    outcome = asyncio.run(run_protocol(run_cfg, folder, make, console=console, live=False,
                                       setup=lambda rig: agent.attach_scale(rig.scale), trigger=False))
    files = list_episodes(folder)
    if not files and outcome.status.bottles_done:
        raise TuneRefused(f"no response: the refill check found the bottle empty before the identification "
                          f"({outcome.status.message or 'inverted = upright'})")
    if not outcome.ok or not files:
        raise TuneRefused(f"the identification trial did not complete ({outcome.stop_reason or 'no file'})")
    res = outcome.status.results[-1]
    if res.file is None:
        raise TuneRefused("the identification trial did not complete: no file written")
    ep = read_episode(res.file, extra=(AGENT_ACTION,))
    drip = None
    if "scale" in sink and math.isfinite(sink.get("scale_before", math.nan)):
        drip = (sink["scale"][:, 0], sink["scale"][:, 1] - sink["scale_before"])
    return analyse(ep, agent, cfg, s, settle_trace=sink.get("trace"), drip=drip)


def tuned_config(cfg: Config, ident: Identification) -> Config:
    """``cfg`` with the PI teacher's tuned gains and setpoint offset, and the grasp from the bottle."""
    data = cfg.model_dump()
    pi = data["agents"]["pi"]
    pi["kp_mm_pa"] = float(f"{ident.gains['kp']:.4g}")
    pi["ki_mm_pa_s"] = float(f"{ident.gains['ki']:.4g}")
    pi["alpha"] = float(f"{ident.gains['alpha']:.5g}")
    pi["setpoint_offset_pa"] = float(round(ident.setpoint_offset_pa))
    data["protocol"]["grasp_width_mm"] = float(cfg.grasp_width_mm)
    if ident.settle is not None:
        data["protocol"]["settle_s"] = float(round(ident.settle.settle_s, 2))
    # A start far above a low working point dumps the trial's liquid before regulation settles:
    # the P_init window shrinks with the offset (never grows).
    k = min(1.0, ident.setpoint_offset_pa / cfg.agents.pi.setpoint_offset_pa) \
        if cfg.agents.pi.setpoint_offset_pa > 0 else 1.0
    lo, hi = cfg.protocol.p_init_window_pa
    data["protocol"]["p_init_window_pa"] = [float(round(lo * k)), float(round(hi * k))]
    out = _validated(data)
    out._source = cfg.source
    return out


@dataclass
class Validation:
    label: str
    sigma: list[float]
    flow: list[float]
    stops: list[str]
    complete: list[bool]
    bottles_empty: int
    sim_seconds: float
    heads: list[float] = field(default_factory=list)      # P_rest - P_upright per trial (Pa)
    offsets: list[float] = field(default_factory=list)    # setpoint - P_rest per trial (Pa)

    def summary(self) -> dict[str, Any]:
        sig = np.array([x for x in self.sigma if math.isfinite(x)])
        fl = np.array([x for x in self.flow if math.isfinite(x)])
        return {
            "trials": len(self.sigma),
            "sigma_mean": float(sig.mean()) if len(sig) else math.nan,
            "sigma_sd": float(sig.std(ddof=1)) if len(sig) > 1 else 0.0,
            "sigma_max": float(sig.max()) if len(sig) else math.nan,
            "flow_median": float(np.median(fl)) if len(fl) else math.nan,
            "flow_min": float(fl.min()) if len(fl) else math.nan,
            "flow_max": float(fl.max()) if len(fl) else math.nan,
            "on_scale": sum(1 for r in self.stops if r == "scale"),
            "stops": {r: self.stops.count(r) for r in sorted(set(self.stops))},
            "bottles_empty": self.bottles_empty,
        }


def validate(cfg: Config, folder: Path, label: str, trials: int | None, bottles: int | None = 1,
             console: Any = None) -> Validation:
    """PI trials with ``cfg``'s teacher; with ``bottles`` the run goes on until the refill check
    has found that many bottles empty (or ``trials`` were done)."""
    from squeezelab.agents.registry import make_agent
    from squeezelab.session import run_collection

    agent = make_agent("pi", cfg)
    outcome = asyncio.run(run_collection(cfg, agent, folder, trials=trials, bottles=bottles, console=console,
                                         live=False))
    rs = outcome.status.results
    heads, offsets = [], []
    for r in rs:
        a = read_episode(r.file, gripper=False, phase=False, attrs=("p_rest", "p_upright", "setpoint")).attrs \
            if r.file is not None else {}
        heads.append(float(a.get("p_rest", math.nan)) - float(a.get("p_upright", math.nan)))
        offsets.append(float(a.get("setpoint", math.nan)) - float(a.get("p_rest", math.nan)))
    return Validation(label=label, sigma=[r.sigma_pa for r in rs], flow=[r.flow_g_s for r in rs],
                      stops=[r.stop_reason for r in rs], complete=[r.complete for r in rs],
                      bottles_empty=outcome.status.bottles_done, sim_seconds=outcome.sim_seconds,
                      heads=heads, offsets=offsets)


def _trial_rows(v: Validation) -> list[tuple[float, float, float]]:
    """(head, offset, flow) of the validation's trials that say something about the flow law."""
    return [(h, o, q) for h, o, q in zip(v.heads, v.offsets, v.flow)
            if all(math.isfinite(x) for x in (h, o, q)) and q > 0 and h + o > 0]


def _offset_for_median(rows: list[tuple[float, float, float]], m: float, goal: float) -> float:
    """Bisection for the offset whose median predicted flow is ``goal`` (within 0.2 .. 4x the median offset)."""
    def median_at(off: float) -> float:
        return float(np.median([q * (max(h + off, 1.0) / (h + o)) ** m for h, o, q in rows]))

    o0 = float(np.median([o for _, o, _ in rows]))
    lo, hi = 0.2 * o0, 4.0 * o0
    if not (median_at(lo) <= goal <= median_at(hi)):
        return lo if median_at(lo) > goal else hi
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if median_at(mid) < goal:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def validation_exponent(v: Validation, target: float, span: float = 2.0, min_trials: int = 4) -> float:
    """The flow law's local exponent ``m`` (``Q ~ (head + offset)^m``) from the validation's own trials:
    a least-squares slope of log flow against log gauge over the trials whose flow lies within
    ``span``x of ``target`` (the bottle's life spreads the heads, hence the gauges); NaN with
    fewer than ``min_trials`` of them, a gauge spread under 5 %, or a slope outside 0.7 .. 5."""
    rows = [(h + o, q) for h, o, q in _trial_rows(v) if target / span <= q <= target * span]
    if len(rows) < min_trials:
        return math.nan
    lg = np.log([g for g, _ in rows])
    lq = np.log([q for _, q in rows])
    if np.ptp(lg) < math.log(1.05):
        return math.nan
    m = float(np.polyfit(lg, lq, 1)[0])
    return m if 0.7 <= m <= 5.0 else math.nan


def refine_offset(v: Validation, exponent: float, target: float, *, min_flow: float = math.nan,
                  max_median: float = math.nan) -> float:
    """The setpoint offset that puts the median validation flow on ``target``.

    Each trial's flow is carried to a new offset by the identified local law
    ``Q ~ (head + offset)^m`` (``head`` = its P_rest - P_upright); the offset is found by
    bisection on the median of those predictions.  With ``min_flow`` (the flow that fills the
    scale before the timeout) the offset is raised, if need be, until every trial's prediction
    reaches it -- but never past the offset whose median prediction is ``max_median``: the trials
    at the end of a bottle, whose head at rest is lower, are fed as far as the median allows.
    NaN when the trials say nothing."""
    rows = _trial_rows(v)
    if len(rows) < 2:
        return math.nan
    m = min(max(exponent, 0.7), 5.0)
    m_v = validation_exponent(v, target)
    if math.isfinite(m_v):
        m = m_v
    off = _offset_for_median(rows, m, target)
    if math.isfinite(min_flow) and min_flow > 0:
        need = max((h + o) * (min_flow / q) ** (1.0 / m) - h for h, o, q in rows)
        if need > off:
            cap = _offset_for_median(rows, m, max_median) if math.isfinite(max_median) else need
            off = max(off, min(need, cap))
    return float(off)


def refill_threshold_for_flow(v: Validation, min_flow: float) -> float:
    """The head at rest (Pa over P_upright) below which a trial at the validation's offset gets less than
    ``min_flow``: the gauge where the trials' flow crosses ``min_flow`` (log flow interpolated over the
    gauge ``head + offset``, the trials sorted by gauge), minus the offset.  NaN when no trial's flow is
    below ``min_flow`` or none above it (nothing to interpolate)."""
    rows = sorted((h + o, q, o) for h, o, q in _trial_rows(v))
    if not rows or not any(q < min_flow for _, q, _ in rows) or not any(q >= min_flow for _, q, _ in rows):
        return math.nan
    g = np.array([r[0] for r in rows])
    lq = np.maximum.accumulate(np.log([r[1] for r in rows]))     # the law rises with the pressure
    k = int(np.argmax(lq >= math.log(min_flow)))
    if k == 0:
        return math.nan
    f = (math.log(min_flow) - lq[k - 1]) / (lq[k] - lq[k - 1]) if lq[k] > lq[k - 1] else 1.0
    g_min = float(g[k - 1] + f * (g[k] - g[k - 1]))
    return g_min - float(np.median([r[2] for r in rows]))


def validation_score(v: Validation, target: float, sigma_max: float = 35.0,
                     flow_tol: float = 0.25) -> tuple[int, int, float]:
    """How well a validation meets the targets, to compare two (larger is better): the number of
    targets met (σ, median flow, every trial on the scale), then minus the trials not ended on the
    scale, then minus the median flow's log distance from the target."""
    x = v.summary()
    med = x["flow_median"]
    met = int(x["sigma_mean"] <= sigma_max) + int(abs(med - target) <= flow_tol * target) \
        + int(x["on_scale"] == x["trials"] > 0)
    return met, x["on_scale"] - x["trials"], -abs(math.log(med / target)) if med > 0 else -math.inf


@dataclass
class TuneResult:
    ident: Identification
    current: Config
    tuned: Config
    validation: Validation | None = None
    baseline: Validation | None = None
    refinements: list[tuple[float, float]] = field(default_factory=list)   # (offset, median flow) before each
    settings: TuneSettings | None = None

    def checks(self, target_flow: float, sigma_max: float = 35.0, flow_tol: float = 0.25) -> dict[str, bool]:
        """The issue's targets on the validation (empty when it was not run)."""
        if self.validation is None:
            return {}
        v = self.validation.summary()
        out = {
            f"σ ≤ {sigma_max:g} Pa (mean)": v["sigma_mean"] <= sigma_max,
            f"flow within {100 * flow_tol:.0f} % of {target_flow:g} g/s (median)":
                abs(v["flow_median"] - target_flow) <= flow_tol * target_flow,
            "every trial ended on the scale": v["on_scale"] == v["trials"] and v["trials"] > 0,
        }
        if self.validation.bottles_empty or v["stops"]:
            out["the refill check found the bottle empty"] = self.validation.bottles_empty >= 1
        if self.baseline is not None:
            b = self.baseline.summary()
            out["σ within 15 % of the current settings'"] = v["sigma_mean"] <= 1.15 * b["sigma_mean"]
        return out


def rig_config_for_tune(cfg: Config) -> Config:
    """The rig without the camera (the experiment does not look; it costs time on the simulated rig)."""
    data = cfg.model_dump()
    data["rig"]["camera"] = {"driver": "none"}
    out = _validated(data)
    out._source = cfg.source
    return out


def tune(cfg: Config, *, settings: TuneSettings | None = None, trials: int | None = None, bottles: int | None = 1,
         compare: bool = False, workdir: Path | None = None, console: Any = None) -> TuneResult:
    """Identify, tune, and (``trials != 0``) validate on the rig ``cfg`` describes."""
    s = settings or TuneSettings()
    run_cfg = rig_config_for_tune(cfg)
    with tempfile.TemporaryDirectory(prefix="squeezelab-tune-") as tmp:
        root = Path(workdir) if workdir is not None else Path(tmp)
        ident = identify(run_cfg, root, s, console=console)
        tuned = tuned_config(cfg, ident)
        result = TuneResult(ident=ident, current=cfg, tuned=tuned, settings=s)
        if trials != 0:
            result.validation = validate(rig_config_for_tune(tuned), root / "validate-tuned", "tuned", trials,
                                         bottles, console)
            # The scale must fill before the timeout: the flow that does it, with a margin for the
            # trial's start (P_init is drawn around P_rest) -- the floor of the refinement.
            min_flow = s.refine_min_flow_margin * cfg.protocol.s_max_g / cfg.protocol.max_duration_s
            for k in range(s.refine_rounds):
                before = result.validation.summary()
                med = before["flow_median"]
                timeouts = before["trials"] - before["on_scale"]
                if not math.isfinite(med) or (abs(med - s.target_flow_g_s) <= s.refine_tol * s.target_flow_g_s
                                              and timeouts == 0):
                    break
                off = refine_offset(result.validation, ident.flow_exponent, s.target_flow_g_s,
                                    min_flow=min_flow, max_median=s.refine_median_max * s.target_flow_g_s)
                if not math.isfinite(off):
                    break
                old_off = ident.setpoint_offset_pa
                off = float(min(max(off, s.refine_step[0] * old_off), s.refine_step[1] * old_off, s.max_offset_pa))
                if abs(off - old_off) < 0.02 * old_off:
                    ident.notes.append(f"validation flow {med:.2f} g/s at {old_off:.0f} Pa ({before['on_scale']}/"
                                       f"{before['trials']} on the scale): the refinement finds {off:.0f} Pa, "
                                       f"no change")
                    break
                ident.setpoint_offset_pa = off
                new_cfg = tuned_config(cfg, ident)
                v = validate(rig_config_for_tune(new_cfg), root / f"validate-tuned-{k + 1}", "tuned", trials,
                             bottles, console)
                after = v.summary()
                if validation_score(v, s.target_flow_g_s) <= validation_score(result.validation, s.target_flow_g_s):
                    ident.setpoint_offset_pa = old_off
                    ident.notes.append(f"validation flow {med:.2f} g/s at {old_off:.0f} Pa ({before['on_scale']}/"
                                       f"{before['trials']} on the scale); {off:.0f} Pa did no better "
                                       f"({after['flow_median']:.2f} g/s, {after['on_scale']}/{after['trials']}): kept")
                    break
                result.refinements.append((old_off, med))
                ident.notes.append(f"validation flow {med:.2f} g/s at {old_off:.0f} Pa ({before['on_scale']}/"
                                   f"{before['trials']} on the scale): offset refined to {off:.0f} Pa")
                result.tuned, result.validation = new_cfg, v
            if s.refill_for_flow and result.validation.summary()["on_scale"] < result.validation.summary()["trials"]:
                _refill_for_flow(cfg, ident, result, s, min_flow, root, trials, bottles, console)
            if compare:
                result.baseline = validate(run_cfg, root / "validate-current", "current", trials, bottles, console)
    return result


def _refill_for_flow(cfg: Config, ident: Identification, result: TuneResult, s: TuneSettings, min_flow: float,
                     root: Path, trials: int | None, bottles: int | None, console: Any) -> None:
    """``TuneSettings.refill_for_flow`` (on by default): the refill check calls the bottle empty below the
    head at which the tuned offset no longer gives ``min_flow``; validated again and kept only if it does
    better."""
    v0 = result.validation
    h_min = refill_threshold_for_flow(v0, min_flow)
    thr0 = cfg.protocol.empty_threshold_pa
    if not (math.isfinite(h_min) and h_min > thr0):
        return
    data = result.tuned.model_dump()
    data["protocol"]["empty_threshold_pa"] = float(round(h_min))
    new_cfg = _validated(data)
    new_cfg._source = cfg.source
    v = validate(rig_config_for_tune(new_cfg), root / "validate-refill", "tuned", trials, bottles, console)
    before, after = v0.summary(), v.summary()
    if validation_score(v, s.target_flow_g_s) > validation_score(v0, s.target_flow_g_s) and after["bottles_empty"]:
        ident.notes.append(f"refill check at {h_min:.0f} Pa (not {thr0:g}): below that head at rest the offset gives "
                           f"under {min_flow:.2f} g/s ({before['on_scale']}/{before['trials']} -> {after['on_scale']}/"
                           f"{after['trials']} on the scale)")
        result.tuned, result.validation = new_cfg, v
    else:
        ident.notes.append(f"refill check at {h_min:.0f} Pa did no better ({after['on_scale']}/{after['trials']} on "
                           f"the scale): kept at {thr0:g} Pa")


def config_text(cfg: Config, header: str = "") -> str:
    """``cfg`` as the text of a rig config that loads with ``--config``, ``header`` (comments) first."""
    return (header + "\n" if header else "") + cfg.to_toml()


def write_config(cfg: Config, path: Path, header: str = "") -> None:
    """Write ``cfg`` as a rig config that loads with ``--config``, whole or not at all (a temporary
    beside it, fsync, rename; :func:`squeezelab.outputs.atomic_write_text`).  ``squeezelab tune
    --out`` publishes through :func:`squeezelab.outputs.publish_file` instead (locked, no
    replacing without ``--overwrite``); this is for callers that own ``path``."""
    from squeezelab.outputs import atomic_write_text, make_dir

    path = Path(path)
    make_dir(path.parent)
    atomic_write_text(path, config_text(cfg, header))


# ---------------------------------------------------------------------------
# Generalisation: sigma per bottle preset
# ---------------------------------------------------------------------------


def _row(preset: str, agent: str, v: Validation, note: str = "") -> dict[str, Any]:
    scored = [float(x) for x, c in zip(v.sigma, v.complete) if c and math.isfinite(x)]
    return {"preset": preset, "agent": agent, **v.summary(), "note": note, "sigma_trials": scored}


def generalisation(base: Config, presets: list[str], checkpoints: dict[str, Path], *, tuned: bool = True,
                   trials: int | None = None, out: Path | None = None, device: str = "cpu", console: Any = None,
                   configure: Callable[[str], Config] | None = None) -> list[dict[str, Any]]:
    """For each preset: the PI teacher (tuned on it first when ``tuned``) and each checkpoint's policy,
    ``trials`` trials each (default: one bottle until the refill check finds it empty).

    ``configure(preset)`` gives the rig config for one preset (default: ``base`` with its bottle
    replaced by the preset, :func:`squeezelab.config.with_bottle_preset`).  Trials go to
    ``out/<preset label>/`` (a temporary folder when ``out`` is None)."""
    from squeezelab.config import preset_label, with_bottle_preset

    make = configure or (lambda name: with_bottle_preset(base, name))
    rows: list[dict[str, Any]] = []
    bottles = 1            # with --trials: at most that many, but never past the first empty bottle
    with tempfile.TemporaryDirectory(prefix="squeezelab-generalise-") as tmp:
        root = Path(out) if out is not None else Path(tmp)
        for name in presets:
            cfg = make(name)
            where = root / preset_label(name)
            pi_cfg, note, v = cfg, "as configured", None
            if tuned:
                try:
                    # The tune's own validation (after its offset refinement) is the PI row.
                    res = tune(cfg, trials=trials, bottles=bottles, workdir=where / "tune")
                    pi_cfg, v = res.tuned, res.validation
                    note = (f"tuned: Kp {pi_cfg.agents.pi.kp_mm_pa:.2g}, Ki {pi_cfg.agents.pi.ki_mm_pa_s:.2g}, "
                            f"offset {pi_cfg.agents.pi.setpoint_offset_pa:.0f} Pa")
                except TuneRefused as e:
                    note = f"tune refused ({e}); as configured"
            if v is None:
                v = validate(rig_config_for_tune(pi_cfg), where / "pi", "pi", trials, bottles, console)
            rows.append(_row(name, "PI", v, note))
            for label, ckpt in checkpoints.items():
                rows.append(_policy_row(pi_cfg, name, label, ckpt, where / f"act-{label}", trials, bottles,
                                        device, console))
    return rows


def _policy_row(cfg: Config, preset: str, label: str, ckpt: Path, folder: Path, trials: int | None,
                bottles: int | None, device: str, console: Any) -> dict[str, Any]:
    """Evaluate one trained policy on one preset (the rig as the config says, camera included)."""
    from squeezelab.agents.act.policy import ACTAgent, agent_options
    from squeezelab.session import run_collection

    a = cfg.agents.act
    try:
        agent = ACTAgent.from_checkpoint(ckpt, **agent_options(a), device=device)
        agent.check_rig(cfg)
    except Exception as e:  # noqa: BLE001 - one line in the table, the other rows still run
        return {"preset": preset, "agent": f"Π {label}", "trials": 0, "note": f"not run: {e}"}
    agent.p_init = cfg.protocol.p_init
    outcome = asyncio.run(run_collection(cfg, agent, folder, trials=trials, bottles=bottles, console=console,
                                         live=False, agent_attrs=agent.episode_attrs()))
    rs = outcome.status.results
    v = Validation(label=label, sigma=[r.sigma_pa for r in rs], flow=[r.flow_g_s for r in rs],
                   stops=[r.stop_reason for r in rs], complete=[r.complete for r in rs],
                   bottles_empty=outcome.status.bottles_done, sim_seconds=outcome.sim_seconds)
    return _row(preset, f"Π {label}", v, f"checkpoint {agent.checkpoint_id}")


def _validated(data: dict) -> Config:
    """The tuned config, validated: a tuned number outside its range (an offset rounded to 0)
    is one line naming the key, not a traceback."""
    from pydantic import ValidationError

    from squeezelab.config import ConfigError, format_validation_error

    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, "tuned config")) from None
