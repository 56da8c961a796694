"""Simulated people for the manual trials: they hold the bottle, turn it and squeeze it by hand.

Two parts, built by the rig for the ``sim`` hand (``rig.hand.driver = "sim"``):

* :class:`SimHand` -- the rig's hand (:class:`~squeezelab.devices.Hand`).  The
  manual protocol tells the person what to do through
  ``hand.instruct(instruction)``; the simulated person reads the
  :class:`~squeezelab.devices.Instruction`'s fields and does it: takes the
  (full) bottle, turns it upright or upside down (``world.turn``,
  ``hand.turn_s``), starts squeezing, lets go.  Like a person it answers once
  the bottle is turned.
* :class:`HandModel` -- the squeezing hand, an event source of the simulator
  (updated ``rate_hz`` times a second), which sets the volume the hand presses
  out of the bottle (``world.hand_ml``).  There is no gripper.

A person watches the stream (never the pressure): the flow seen a perception
delay ago, judged with multiplicative noise.  Squeezing a bottle takes more
force than a trigger, so compared with the teleoperator a hand corrects less
often, more coarsely (a smallest correction; smaller wishes are skipped or
rounded up), more slowly (lag and a speed limit), and shakes more.  People
differ: each has a *skill* (0 worst .. 1 best) that sets every parameter
between the config's ``(best, worst)`` pair -- the skills of successive people
follow a golden-ratio sequence from a seeded start, with a little jitter, so
any group of people spans the range as a real group would -- and tries a
*strategy* per trial, more often a good one when skilled:

``steady``  squeeze until a stream shows, then intermittent corrections plus a
            steady squeeze rate that the corrections adapt (the teleoperator's way);
``pulse``   the same, pumping the bottle on top (a rhythmic squeeze and release);
``ramp``    squeeze at a constant guessed rate, correcting only now and then;
``over``    squeeze hard to a strong stream, hold it, then relax into steady.

Fatigue: the tremor and the wander of the grip grow over a trial and over the
bottle (trial by trial), corrections come slower over the bottle, and a tired
grip sags (relaxes) so that the person has to keep correcting.

Every person draws from a generator of their own (the seed and their index),
so a person squeezes the same whatever happened to the people before them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from squeezelab.clock import Clock
from squeezelab.config import Config
from squeezelab.devices import Hand, Instruction
from squeezelab.sim.engine import SimEngine
from squeezelab.sim.params import HandModelConfig
from squeezelab.sim.perception import SeenFlow
from squeezelab.sim.randoms import Randoms

STRATEGIES = ("steady", "pulse", "ramp", "over")
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0

RELAXED = "relaxed"     # not squeezing (holding, turning, between trials)
REACT = "react"         # told to start; the squeeze begins after a reaction time
SEARCH = "search"       # squeezing until a stream shows
OVER_UP = "over up"     # over-squeeze: squeezing hard to a strong stream
OVER_HOLD = "over hold" # ... holding it
REGULATE = "regulate"   # watching the stream and correcting


def _lerp(pair: tuple[float, float], skill: float) -> float:
    """``pair = (best, worst)``: the value for a person of ``skill`` (1 best, 0 worst)."""
    best, worst = pair
    return worst + (best - worst) * skill


@dataclass(frozen=True)
class Person:
    """One simulated person's skills (drawn once per person)."""

    index: int
    skill: float            # 0 worst .. 1 best
    target_g_s: float       # the flow they aim for
    reaction_s: float
    delay_s: float
    judge_sd: float
    slowness: float         # factor on the time between corrections
    gain_ml: float          # squeeze change per g/s of judged error
    min_step_ml: float
    rate_prior: float       # steady squeeze rate at a trial's start, share of the aimed flow
    tau_s: float            # lag of the hand
    max_speed_ml_s: float
    tremor_ml: float
    drift_ml: float
    weights: tuple[float, float, float, float]


class HandModel:
    """The hand of the current person, squeezing the simulated bottle (``world.hand_ml``)."""

    def __init__(self, cfg: HandModelConfig, world: Any, rng: np.random.Generator) -> None:
        self.c = cfg
        self.world = world
        # One integer from the named stream seeds every person's own generator; one number places
        # the first person's skill, the next ones follow a golden-ratio sequence (well spread for
        # any number of people, as a lab recruits people of every skill).
        self._base = int(rng.integers(0, 2**31 - 1))
        self._skill0 = float(rng.random())
        self.person: Person | None = None
        self.rng = Randoms(np.random.default_rng(0), block=512)
        self.state = RELAXED
        self.strategy = ""
        self.strategies: list[str] = []      # per trial, in order (for reports and tests)
        self.trial_in_bottle = 0
        self.target = 0.0
        self.intent = 0.0        # the squeeze the person means (mL)
        self.rate = 0.0          # steady squeeze rate on top (mL/s)
        self.hand = 0.0          # the squeeze the hand actually gives (mL)
        self.drift = 0.0
        self._tremor_phase = 0.0
        self._t_last: float | None = None
        self._t_start = math.nan
        self._t_reg = math.nan
        self._next_look = math.inf
        self._hold_until = math.inf
        self._pulse_hz = 0.0
        self._pulse_ml = 0.0
        self._over_bias = 1.0
        self._seen = SeenFlow()

    # ------------------------------------------------------------------ people and trials
    def new_person(self, index: int) -> Person:
        """The next person takes the bottle: draw their skills from their own generator."""
        c = self.c
        gen = np.random.default_rng(np.random.SeedSequence([self._base, index]))
        self.rng = Randoms(gen, block=512)
        u = self.rng.uniform
        spread = (self._skill0 + index * GOLDEN) % 1.0
        skill = min(1.0, max(0.0, spread + c.skill_jitter * u(-1.0, 1.0)))
        weights = tuple(_lerp((b, w), skill) for b, w in zip(c.strategy_best, c.strategy_worst))
        target = _lerp(c.target_flow_g_s, skill) * math.exp(c.target_person_sd * self.rng.normal())
        self.person = Person(
            index=index, skill=skill, target_g_s=target,
            reaction_s=_lerp(c.reaction_s, skill), delay_s=_lerp(c.delay_s, skill),
            judge_sd=_lerp(c.judge_sd, skill), slowness=_lerp(c.slowness, skill),
            gain_ml=_lerp(c.gain_ml_per_g_s, skill), min_step_ml=_lerp(c.min_step_ml, skill),
            rate_prior=_lerp(c.rate_prior, skill), tau_s=_lerp(c.hand_tau_s, skill),
            max_speed_ml_s=_lerp(c.max_speed_ml_s, skill), tremor_ml=_lerp(c.tremor_ml, skill),
            drift_ml=_lerp(c.drift_ml, skill), weights=weights,  # type: ignore[arg-type]
        )
        self.trial_in_bottle = 0
        self.release()
        return self.person

    def start(self, t: float, trial_in_bottle: int | None = None) -> None:
        """Told to squeeze: pick this trial's strategy and aim; squeeze after a reaction time."""
        if self.person is None:
            self.new_person(0)
        assert self.person is not None
        c, pp, r = self.c, self.person, self.rng
        self.trial_in_bottle = trial_in_bottle if trial_in_bottle is not None else self.trial_in_bottle + 1
        self.strategy = STRATEGIES[r.choice(pp.weights)]
        self.strategies.append(self.strategy)
        self.target = pp.target_g_s * math.exp(c.target_sd * r.normal())
        self.rate = pp.rate_prior * self.target
        if self.strategy == "ramp":
            self.rate = self.target * r.uniform(*c.ramp_error)
        self._pulse_hz = r.uniform(*c.pulse_hz)
        self._pulse_ml = r.uniform(*c.pulse_ml)
        self._over_bias = math.exp(pp.judge_sd * r.normal())
        self._t_start = t + pp.reaction_s
        self._t_reg = math.nan
        self._next_look = self._t_start + self._interval()
        self.intent = 0.0
        self.state = REACT

    def release(self) -> None:
        """Let go of the squeeze (the hand opens at its own speed)."""
        self.state = RELAXED
        self.intent = 0.0
        self.rate = 0.0

    # ------------------------------------------------------------------ perception and decisions
    def _judge(self, t: float) -> float:
        assert self.person is not None
        return self._seen.at(t - self.person.delay_s) * math.exp(self.person.judge_sd * self.rng.normal())

    def _fatigue_bottle(self) -> float:
        return 1.0 + self.c.fatigue_bottle * max(0, self.trial_in_bottle - 1)

    def _interval(self) -> float:
        assert self.person is not None
        c = self.c
        if self.strategy == "ramp" and self.state == REGULATE:
            return self.rng.uniform(*c.ramp_interval_s)
        return self.rng.uniform(*c.interval_s) * self.person.slowness * self._fatigue_bottle()

    def _correct(self, t: float) -> None:
        assert self.person is not None
        c, pp = self.c, self.person
        err = self.target - self._judge(t)
        step = pp.gain_ml * err * math.exp(c.gain_sd * self.rng.normal())
        if abs(step) < pp.min_step_ml:
            # A hand cannot press a little: small wishes are skipped, the others rounded up.
            if abs(step) < 0.5 * pp.min_step_ml:
                step = 0.0
            else:
                step = math.copysign(pp.min_step_ml, step)
        self.intent += step
        if self.strategy != "ramp":
            self.rate = max(0.0, self.rate + c.rate_gain * err)

    # ------------------------------------------------------------------ the simulator's event source
    def first_event(self, t: float) -> float:
        return t + 1.0 / self.c.rate_hz

    def on_event(self, t: float) -> float:
        self.step(t)
        return t + 1.0 / self.c.rate_hz

    def step(self, t: float) -> None:
        """Advance the hand to ``t`` (the world is already there) and set ``world.hand_ml``."""
        c = self.c
        dt = 0.0 if self._t_last is None else max(0.0, t - self._t_last)
        self._t_last = t
        world = self.world
        self._seen.record(t, world.stream_flow_g_s())
        pp = self.person
        if pp is None:
            return
        if self.state == REACT and t >= self._t_start:
            self.state = OVER_UP if self.strategy == "over" else SEARCH
        if self.state == SEARCH:
            # Squeezing until the stream comes is watched all along, not in intermittent looks.
            self.intent += c.search_ml_s * dt
            if self._seen.at(t - pp.delay_s) * self._over_bias >= c.break_flow_g_s:
                self._begin_regulating(t)
        elif self.state == OVER_UP:
            self.intent += pp.max_speed_ml_s * dt
            if self._seen.at(t - pp.delay_s) * self._over_bias >= c.over_factor * self.target:
                self.state = OVER_HOLD
                self._hold_until = t + c.over_hold_s
        elif self.state == OVER_HOLD and t >= self._hold_until:
            self._begin_regulating(t)
        elapsed = t - self._t_start if math.isfinite(self._t_start) else 0.0
        if self.state == REGULATE:
            tired = self.c.fatigue_trial * max(0.0, elapsed) / 10.0 + (self._fatigue_bottle() - 1.0)
            self.intent += (self.rate - c.sag_ml_s * min(1.0, tired)) * dt
            if t >= self._next_look:
                self._next_look = t + self._interval()
                self._correct(t)
        self.intent = min(c.max_squeeze_ml, max(0.0, self.intent))
        goal = self.intent
        if self.state == REGULATE and self.strategy == "pulse":
            goal += self._pulse_ml * 0.5 * (1.0 - math.cos(2.0 * math.pi * self._pulse_hz * (t - self._t_reg)))

        # The hand: a lag behind the intended squeeze, never faster than the hand can press.
        if dt > 0.0:
            if self.state == RELAXED:
                # Letting go is quick: the hand opens and the walls spring back.
                self.hand += (goal - self.hand) * min(1.0, dt / c.release_tau_s)
            else:
                move = (goal - self.hand) * min(1.0, dt / pp.tau_s)
                lim = pp.max_speed_ml_s * dt
                self.hand += min(lim, max(-lim, move))
            k = dt / c.drift_tau_s
            self.drift += -self.drift * k + math.sqrt(2.0 * k) * self.rng.normal()
            self._tremor_phase += 2.0 * math.pi * c.tremor_hz * dt
        squeezing = self.state not in (RELAXED, REACT)
        shake = 0.0
        if squeezing:
            grow = (1.0 + c.fatigue_trial * max(0.0, elapsed) / 10.0) * self._fatigue_bottle()
            shake = grow * (pp.tremor_ml * math.sin(self._tremor_phase) + pp.drift_ml * self.drift)
        world.hand_ml = max(0.0, self.hand + shake)

    def _begin_regulating(self, t: float) -> None:
        self.state = REGULATE
        self._t_reg = t
        self._next_look = t + self._interval()


class SimHand(Hand):
    """The ``sim`` hand: simulated people who do what the manual protocol's instructions
    ask, the :class:`HandModel` squeezing the simulated bottle (parameters: ``[sim.hand]``)."""

    driver = "sim"

    def __init__(self, cfg: Config, clock: Clock, engine: SimEngine) -> None:
        super().__init__(clock)
        self.engine = engine
        self.c = cfg.sim.hand
        self.hand = HandModel(self.c, engine.world, engine.rng("hand"))
        engine.add(self.hand)
        #: Every instruction's kind, in order (for the tests).
        self.told: list[str] = []

    @property
    def where(self) -> str:
        return "simulated people"

    async def instruct(self, instruction: Instruction) -> None:
        kind = instruction.kind
        self.told.append(kind)
        engine = self.engine
        now = engine.sync()
        world = engine.world
        if kind == "person":
            self.hand.new_person(instruction.person)
        elif kind in ("upright", "empty", "release"):
            self.hand.release()
            if world.orient > 0.0:
                world.turn(now, self.c.turn_s, inverted=False)
                await engine.clock.sleep(self.c.turn_s)
        elif kind == "invert":
            self.hand.release()
            if world.orient < 1.0:
                world.turn(now, self.c.turn_s, inverted=True)
                await engine.clock.sleep(self.c.turn_s)
        elif kind == "squeeze":
            self.hand.start(now, instruction.trial_in_bottle)
