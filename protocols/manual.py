"""Manual trials (the paper's first dataset) as an explicit state machine.

People squeeze the instrumented bottle by hand, "in whatever way they deem
fit", trying to keep the stream constant by looking at it.  Each person gets
a full bottle and does 10 s trials until it is empty; only the bottle is
recorded -- its pressure, at the sensor's own rate.  No robot, no scale, no
camera: the rig is the pressure sensor and the hand that squeezes it
(:data:`MANUAL_KINDS`).

Read it top to bottom; each state is one method that does its work and
returns the next state::

    NEW_PERSON ─► (REFILL) ─► GREET ─► UPRIGHT ─► EQUALISE ─► INVERT ─► SETTLE ─► EMPTY_CHECK ─┬─► PROMPT ─► RECORD ─► FINISH_TRIAL ─┐
        ▲                                ▲                                                      │                                   │
        │                                └──────────────────────────────────────────────────────┼───────────────────────────────────┘
        │                                                                                       ▼
        └─────────────────────────────────────────────────────────────── (more people) ◄── EMPTY ─► (all done) DONE

The same flow as the transition table the driver enforces
(:attr:`ManualProtocol.TRANSITIONS`; a test checks this text against it)::

    NEW_PERSON   -> REFILL | GREET
    REFILL       -> GREET
    GREET        -> UPRIGHT
    UPRIGHT      -> EQUALISE
    EQUALISE     -> INVERT
    INVERT       -> SETTLE
    SETTLE       -> EMPTY_CHECK
    EMPTY_CHECK  -> EMPTY | PROMPT
    PROMPT       -> RECORD
    RECORD       -> FINISH_TRIAL
    FINISH_TRIAL -> UPRIGHT | DONE
    EMPTY        -> NEW_PERSON | DONE

* The person is told what to do before every step through the rig's hand
  (:class:`~squeezelab.devices.Hand`): an :class:`~squeezelab.devices.Instruction`
  with its text for a person and what it asks (``kind``) as data.  On the real
  rig the hand is a person at the terminal; on the simulated rig simulated
  people.  The protocol never asks which.
* Empty detection is the main protocol's: the pressure read with the bottle
  held upright (the headspace at atmospheric pressure) is compared with the
  pressure once it hangs upside down and has settled -- remaining liquid adds
  its head (and, while it drips, the yield pressure) to the reading.  Less
  than ``protocol.empty_threshold_pa`` difference means empty: the person is
  done and the next one gets a full bottle.  The inverted reading is the
  trial's ``P_rest``.
* RECORD keeps every pressure notification for ``agents.manual.trial_s``
  (10 s); each is one row of the trial file (``/time`` and
  ``/observations/pressure`` are the notifications' own times and values,
  repeated in ``/bottle/*``), which carries no gripper and no image datasets.

A stop request ends the trial in progress as ``interrupted`` (its file is kept)
and ends the run.  A stale or lost pressure link ends the trial as ``fault``;
once the sensor is healthy again the person is asked to start over from upright.
"""

from __future__ import annotations

import enum
import logging
import math
from typing import Any, Callable

from squeezelab.agents.base import Agent
from squeezelab.config import Config
from squeezelab.dataset import Dataset
from squeezelab.devices import Instruction
from squeezelab.episodes import PHASE_REGULATE, StepRecord
from squeezelab.loop import RunControl, needs_of, unhealthy
from squeezelab.metrics import DISCARD_S
from squeezelab.protocols.base import TrialProtocol, TrialResult
from squeezelab.protocols.common import bottle_is_empty, mean_pressure
from squeezelab.rig import Rig

log = logging.getLogger(__name__)

__all__ = ["ManualProtocol", "ManualState", "MANUAL_KINDS", "Instruction"]

#: The devices a manual trial needs: the bottle, and the hand that squeezes it.
MANUAL_KINDS = ("pressure", "hand")


class ManualState(enum.Enum):
    NEW_PERSON = "new person"
    REFILL = "refill"
    GREET = "greet"
    UPRIGHT = "upright"
    EQUALISE = "equalise"
    INVERT = "invert"
    SETTLE = "settle"
    EMPTY_CHECK = "empty check"
    PROMPT = "prompt"
    RECORD = "record"
    FINISH_TRIAL = "finish trial"
    EMPTY = "empty"
    DONE = "done"


M = ManualState


class ManualProtocol(TrialProtocol):
    """People squeeze the bottle by hand: 10 s trials per person until their bottle is empty."""

    State = ManualState
    START = M.NEW_PERSON
    DONE = M.DONE
    TRANSITIONS = {
        M.NEW_PERSON: (M.REFILL, M.GREET),
        M.REFILL: (M.GREET,),
        M.GREET: (M.UPRIGHT,),
        M.UPRIGHT: (M.EQUALISE,),
        M.EQUALISE: (M.INVERT,),
        M.INVERT: (M.SETTLE,),
        M.SETTLE: (M.EMPTY_CHECK,),
        M.EMPTY_CHECK: (M.EMPTY, M.PROMPT),
        M.PROMPT: (M.RECORD,),
        M.RECORD: (M.FINISH_TRIAL,),
        M.FINISH_TRIAL: (M.UPRIGHT, M.DONE),
        M.EMPTY: (M.NEW_PERSON, M.DONE),
    }
    FINISHING = frozenset({M.RECORD, M.FINISH_TRIAL})
    STOP_TARGETS = (M.DONE,)
    COMPLETE_REASONS = ("timeout",)

    def __init__(
        self,
        cfg: Config,
        rig: Rig,
        agent: Agent,
        dataset: Dataset,
        *,
        people: int,
        trials: int | None,
        control: RunControl,
        seed: int,
        on_trial: Callable[[TrialResult], None] | None = None,
        observer: Any = None,
    ) -> None:
        if people < 1:
            raise ValueError("manual trials need at least one person")
        super().__init__(cfg, rig, agent, dataset, control=control, seed=seed, target_trials=trials,
                         target_bottles=people, on_trial=on_trial, observer=observer)
        self.m = cfg.agents.manual
        self.people = people
        self.needs = needs_of(agent, ("pressure",))
        # Book-keeping across states
        self.first_person = dataset.first_group("person")
        self.bottle = dataset.first_group("bottle")
        self.status.bottle = self.bottle
        self.person_in_run = 0
        self.trial_in_bottle = 0
        self.p_upright = math.nan
        self.p_inverted = math.nan
        self.rows = 0

    @property
    def person(self) -> int:
        return self.first_person + self.person_in_run

    @property
    def trace(self) -> list[ManualState]:
        """Every state entered, in order (for the log and the tests)."""
        return self.status.history  # type: ignore[return-value]

    # ------------------------------------------------------------------ states
    async def new_person(self) -> ManualState:
        self.trial_in_bottle = 0
        self.status.bottle = self.bottle
        # The first person takes the bottle as it is (full); each next one a refilled one.
        return M.REFILL if self.person_in_run > 0 else M.GREET

    async def refill(self) -> ManualState:
        self.status.message = f"refilling the bottle for person {self.person}"
        await self.rig.assistant.refill(self.bottle)
        return M.GREET

    async def greet(self) -> ManualState:
        await self._tell("person", f"Person {self.person_in_run + 1} of {self.people}: take the full bottle. "
                                   f"You will squeeze it in {self.m.trial_s:g} s trials until it is empty")
        return M.UPRIGHT

    async def upright(self) -> ManualState:
        await self._tell("upright", "Stop squeezing and hold the bottle upright, without squeezing it")
        return M.EQUALISE

    async def equalise(self) -> ManualState:
        await self.clock.sleep(self.p.equalise_s)
        self.p_upright = await mean_pressure(self.clock, self.rig.pressure.pressure, self.p.average_s)
        return M.INVERT

    async def invert(self) -> ManualState:
        await self._tell("invert", "Turn the bottle upside down over the cup and hold it still, without squeezing")
        return M.SETTLE

    async def settle(self) -> ManualState:
        await self.clock.sleep(self.p.settle_s)
        self.p_inverted = await mean_pressure(self.clock, self.rig.pressure.pressure, self.p.average_s)
        return M.EMPTY_CHECK

    async def empty_check(self) -> ManualState:
        empty, self.status.message = bottle_is_empty(self.p_inverted, self.p_upright, self.p.empty_threshold_pa)
        return M.EMPTY if empty else M.PROMPT

    async def prompt(self) -> ManualState:
        self.trial_in_bottle += 1
        self.next_trial()
        st = self.status
        st.trial, st.trial_in_bottle = self.trial_index, self.trial_in_bottle
        st.p_rest, st.p_init = self.p_inverted, self.p_inverted
        await self._tell("squeeze", f"Trial {self.trial_in_bottle}: when ready, squeeze for {self.m.trial_s:g} s, "
                                    f"keeping the stream as constant as you can")
        p_rest = self.p_inverted
        self.open_trial({"p_rest": p_rest, "p_init": p_rest, "setpoint": math.nan, "bottle": self.bottle,
                         "person": self.person, "trial_in_bottle": self.trial_in_bottle,
                         "p_upright": self.p_upright},
                        image_shape=None, with_gripper=False, with_trigger=False)
        self.rig.pressure.pressure.drain()        # notifications from before the trial are not part of it
        self.t_origin = self.clock.now()
        self.rows = 0
        return M.RECORD

    async def record(self) -> ManualState:
        """Keep every pressure notification for ``trial_s``; the trial starts now (``/time`` = 0)."""
        clock = self.clock
        end = self.t_origin + self.m.trial_s
        reason, detail = "timeout", ""
        while True:
            now = clock.now()
            if now >= end:
                break
            await clock.sleep_until(min(end, now + self.m.poll_s))
            self._collect(end)
            if self.control.stop_requested:
                why = self.control.reason or "interrupted"
                reason, detail = ("fault" if why == "fault" else "interrupted"), ("" if why == "interrupted" else why)
                break
            problem = unhealthy(self.rig, self.needs)
            if problem is not None:
                reason, detail = "fault", problem
                break
            if self.writer is not None and self.writer.failed:
                reason, detail = "fault", self.writer.failure or "the trial file could not be written"
                break
        self._collect(end)
        self.stop_reason, self.stop_detail = reason, detail
        return M.FINISH_TRIAL

    async def finish_trial(self) -> ManualState:
        reason = self.stop_reason or "interrupted"
        complete = reason == "timeout"
        rate = self.rows / self.m.trial_s if complete else math.nan
        await self.close_trial(reason, self.stop_detail, **({"rate_hz": rate} if math.isfinite(rate) else {}))
        if reason == "fault" and not self.control.stop_requested:
            await self._wait_for_sensor()
        if self.control.stop_requested or self._trials_reached():
            return await self.stop_safely()
        return M.UPRIGHT

    async def empty(self) -> ManualState:
        self.status.bottles_done += 1
        self.status.message = f"person {self.person}: bottle empty after {self.trial_in_bottle} trial(s)"
        log.info(self.status.message)
        await self._tell("empty", "The bottle is empty: turn it upright and put it down. Thank you!")
        self.person_in_run += 1
        self.bottle += 1
        if self.person_in_run >= self.people:
            return M.DONE
        return M.NEW_PERSON

    # ------------------------------------------------------------------ helpers
    def run_entry(self) -> dict[str, Any]:
        return {**super().run_entry(), "people": self.people, "first_bottle": self.bottle,
                "first_person": self.first_person}

    def manifest_extra(self) -> dict[str, Any]:
        return {"person": self.person}

    async def _tell(self, kind: str, text: str) -> None:
        self.status.message = text
        await self.rig.hand.instruct(Instruction(
            kind=kind, text=text, person=self.person, trial=self.trial_index,
            trial_in_bottle=self.trial_in_bottle, duration_s=self.m.trial_s))

    def _trials_reached(self) -> bool:
        return self.target_trials is not None and self.status.trials_done >= self.target_trials

    async def stop_safely(self) -> ManualState:
        try:
            await self._tell("release", "Stop squeezing: the run is over")
        except Exception as e:  # noqa: BLE001 - the run ends either way
            log.error("could not tell the person to stop: %s", e)
        return M.DONE

    def _collect(self, end: float) -> None:
        """Hand the notifications that arrived since the last call to the writer (up to ``end``)."""
        writer = self.writer
        if writer is None:
            return
        got = [s for s in self.rig.pressure.pressure.drain() if self.t_origin <= s.t <= end]
        if not got:
            return
        live = self.live
        nan4 = (0.0, math.nan, math.nan, math.nan)
        for s in got:
            rec = StepRecord(
                t=s.t, phase=PHASE_REGULATE, qpos=None, image=None, pressure=float(s.value), ages=nan4,
                action=None, agent_action=None, command_width=None, tick=s.seq, scheduled=s.t, actual=s.t,
                compute=0.0,
            )
            writer.append(rec)
            if self.observer is not None:
                self.observer.step(rec)
            if s.t - self.t_origin >= DISCARD_S:
                live.sigma.add(float(s.value))
        writer.add_pressure([s.t for s in got], [float(s.value) for s in got])
        self.rows += len(got)
        live.t = got[-1].t - self.t_origin
        live.pressure = float(got[-1].value)

    async def _wait_for_sensor(self) -> None:
        """After a fault: wait (on the clock) until the pressure sensor is healthy again."""
        self.status.message = f"fault: {self.stop_detail}; waiting for the pressure sensor"
        log.warning(self.status.message)
        while not self.control.stop_requested:
            if await self.clock.wait_until(lambda: unhealthy(self.rig, self.needs) is None, timeout=5.0):
                return
