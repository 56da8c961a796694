"""A model of the human teleoperator who squeezes the Gello trigger while watching the stream.

It is the source of the ``sim-operator`` trigger (:class:`OperatorTrigger`,
the rig config's default trigger: ``rig.trigger.driver = "sim-operator"``),
which reads it at 100 Hz; the teleop agent then maps the trigger to the gripper exactly as
it would a person's.  What the model knows of the world is what the paper's
operator knew: whether the robot holds the bottle upside down, and how the
stream looks -- never the pressure.

The operator, trial by trial
----------------------------
* **Waiting.**  Once the robot has turned the bottle upside down, the operator
  waits for the trial to start (``start_after_s``: the protocol lets the bottle
  settle and reads P_rest first), give or take a human start.
* **Start** -- alternating per trial, as the paper's operator was told:
  *from zero flow*, the finger squeezes steadily (``search_rate``) until a
  stream shows, then regulates; *from high flow*, it squeezes quickly
  (``high_rate``) until the stream is well above the aim (``high_factor``),
  holds it a moment and then backs off -- the regulation does the backing off.
* **Regulating** -- intermittent corrections: every 0.3-1 s (``interval_s``)
  the operator judges the flow it saw a perception delay ago, with
  multiplicative noise (``judge_sd``), and moves the finger by ``gain`` x
  (aim - judged) -- a noisy size (``gain_sd``), nothing for errors inside a
  dead band.  Between corrections the finger keeps squeezing at a steady
  speed, which each correction also adapts (``rate_gain``): people learn that
  a bottle needs squeezing harder and harder to keep the same stream.  The aim
  is the lowest constant stream (``target_flow``, near the stream's continuity
  limit), drawn per trial.
* **Motor noise.**  The finger follows the intended position as a damped
  spring (``finger_hz``, ``finger_damping`` < 1: every correction
  overshoots), with a physiological tremor and a slow wander on top.
* **End.**  When the robot turns the bottle upright, the operator lets go.

Every random number comes from one generator (``engine.rng("operator")``) and
is drawn in a fixed order, so under the virtual clock a seed gives the same
operator, trial after trial.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from squeezelab.clock import Clock
from squeezelab.config import Config
from squeezelab.sim.devices import SimTrigger
from squeezelab.sim.engine import SimEngine
from squeezelab.sim.params import OperatorModelConfig
from squeezelab.sim.perception import SeenFlow
from squeezelab.sim.randoms import Randoms

IDLE = "idle"           # bottle not inverted: finger off the trigger
WAITING = "waiting"     # inverted, the trial has not started yet
SEARCH = "search"       # from zero flow: squeezing until a stream shows
HIGH_UP = "high up"     # from high flow: squeezing quickly to a strong stream
HIGH_HOLD = "high hold" # ... holding it a moment
REGULATE = "regulate"   # intermittent corrections


class OperatorModel:
    """The simulated teleoperator: call it with the time, get the trigger position 0..1.

    ``flow()`` is the stream's flow now (g/s) and ``inverted()`` whether the
    robot holds the bottle upside down; both are read at every call, so the
    model's perception history is sampled at the trigger's own rate.
    """

    def __init__(self, cfg: OperatorModelConfig, rng: np.random.Generator,
                 flow: Callable[[], float], inverted: Callable[[], bool]) -> None:
        self.c = cfg
        self.rng = Randoms(rng, block=1024)
        self._flow = flow
        self._inverted = inverted
        self.state = IDLE
        #: Trials done (a squeeze of at least ``min_trial_s``); the start mode alternates on it.
        self.trials = 0
        #: How each trial started, in order ("zero" / "high").
        self.modes: list[str] = []
        self.mode = ""
        self.target = cfg.target_flow_g_s
        self.gain = cfg.gain_per_g_s
        # Finger: intended position, actual position and speed, steady squeeze speed.
        self.aim = 0.0
        self.pos = 0.0
        self.vel = 0.0
        self.rate = 0.0
        self.drift = 0.0
        self._tremor_phase = 0.0
        self._t_last: float | None = None
        self._start_at = math.inf
        self._trial_t0 = math.nan
        self._next_look = math.inf
        self._hold_until = math.inf
        self._high_bias = 1.0
        self._seen = SeenFlow()
        self.value = 0.0
        self.last_judged = math.nan

    @classmethod
    def for_world(cls, cfg: OperatorModelConfig, world, rng: np.random.Generator) -> "OperatorModel":
        """The operator watching the simulated bottle (a :class:`~squeezelab.sim.physics.BottleWorld`)."""
        return cls(cfg, rng, flow=world.stream_flow_g_s, inverted=lambda: world.orient >= 0.999)

    # ------------------------------------------------------------------ perception
    def _judge(self, t: float) -> float:
        """The flow as the operator judges it now: seen a delay ago, with multiplicative noise."""
        c = self.c
        delay = max(0.0, c.delay_s + c.delay_jitter_s * self.rng.normal())
        judged = self._seen.at(t - delay) * math.exp(c.judge_sd * self.rng.normal())
        self.last_judged = judged
        return judged

    def _next_interval(self) -> float:
        lo, hi = self.c.interval_s
        return self.rng.uniform(lo, hi)

    # ------------------------------------------------------------------ trials
    def _begin_trial(self, t: float) -> None:
        c = self.c
        first = c.first_start
        other = "high" if first == "zero" else "zero"
        self.mode = first if self.trials % 2 == 0 else other
        self.target = c.target_flow_g_s * math.exp(c.target_sd * self.rng.normal())
        self.gain = c.gain_per_g_s * math.exp(c.attention_sd * self.rng.normal())
        self.rate = c.rate_prior_per_s
        # How strong this trial's fast squeeze looks to the operator (one judgement for the whole squeeze).
        self._high_bias = math.exp(c.judge_sd * self.rng.normal())
        self._trial_t0 = t
        self._next_look = t + self._next_interval()
        self.state = SEARCH if self.mode == "zero" else HIGH_UP

    def _end_trial(self, t: float) -> None:
        if self.state not in (IDLE, WAITING) and t - self._trial_t0 >= self.c.min_trial_s:
            self.trials += 1
            self.modes.append(self.mode)
        self.state = IDLE
        self.aim = 0.0
        self.rate = 0.0

    def _correct(self, t: float, judged: float) -> None:
        c = self.c
        err = self.target - judged
        if abs(err) > c.deadband_g_s:
            step = self.gain * err * math.exp(c.gain_sd * self.rng.normal())
            self.aim += min(c.max_correction, max(-c.max_correction, step))
            self.rate = min(c.rate_max_per_s, max(0.0, self.rate + c.rate_gain * err))

    # ------------------------------------------------------------------ the call
    def __call__(self, t: float) -> float:
        c = self.c
        dt = 0.0 if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        self._seen.record(t, self._flow())
        inverted = self._inverted()

        # What the operator does (the intended finger position).
        if not inverted:
            if self.state != IDLE:
                self._end_trial(t)
        elif self.state == IDLE:
            self.state = WAITING
            self._start_at = t + max(0.0, c.start_after_s + c.start_jitter_s * self.rng.normal())
        if self.state == WAITING and t >= self._start_at:
            self._begin_trial(t)
        if self.state == SEARCH:
            self.aim += c.search_rate_per_s * dt
            if t >= self._next_look:
                self._next_look = t + self._next_interval()
                judged = self._judge(t)
                if judged >= c.break_flow_g_s:
                    self.state = REGULATE
                    self._correct(t, judged)
        elif self.state == HIGH_UP:
            # A fast squeeze is watched all along (not in intermittent looks): stop once the
            # stream, as seen a perception delay ago, looks strong enough.
            self.aim += c.high_rate_per_s * dt
            if self._seen.at(t - c.delay_s) * self._high_bias >= c.high_factor * self.target:
                self.state = HIGH_HOLD
                self._hold_until = t + c.high_hold_s
        elif self.state == HIGH_HOLD:
            if t >= self._hold_until:
                self.state = REGULATE
                self._next_look = t
        if self.state == REGULATE:
            self.aim += self.rate * dt
            if t >= self._next_look:
                self._next_look = t + self._next_interval()
                self._correct(t, self._judge(t))
        self.aim = min(1.0, max(0.0, self.aim))

        # How the finger moves: a damped spring towards the aim, tremor and wander on top.
        if dt > 0.0:
            w = 2.0 * math.pi * c.finger_hz
            acc = w * w * (self.aim - self.pos) - 2.0 * c.finger_damping * w * self.vel
            self.vel += acc * dt
            self.pos += self.vel * dt
            if self.pos < 0.0:
                self.pos, self.vel = 0.0, max(0.0, self.vel)
            k = dt / c.drift_tau_s
            self.drift += -self.drift * k + c.drift_sd * math.sqrt(2.0 * k) * self.rng.normal()
            self._tremor_phase += 2.0 * math.pi * c.tremor_hz * dt
        on = self.state != IDLE and self.state != WAITING
        v = self.pos
        if on:
            v += c.tremor * math.sin(self._tremor_phase) + self.drift
        self.value = min(1.0, max(0.0, v))
        return self.value


class OperatorTrigger(SimTrigger):
    """The ``sim-operator`` trigger: the simulated Gello trigger, squeezed by the operator model
    watching the simulated stream (parameters: ``[sim.operator]``)."""

    driver = "sim-operator"

    def __init__(self, cfg: Config, clock: Clock, engine: SimEngine) -> None:
        super().__init__(cfg, clock, engine)
        self.model = OperatorModel.for_world(cfg.sim.operator, engine.world, engine.rng("operator"))
        self.source = self.model

    @property
    def where(self) -> str:
        return "simulated trigger, operator model"
