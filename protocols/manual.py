"""Manual trials (the paper's first dataset) as an explicit state machine.

People squeeze the instrumented bottle by hand, "in whatever way they deem
fit", trying to keep the stream constant by looking at it.  Each person gets
a full bottle and does 10 s trials until it is empty; only the bottle is
recorded -- its pressure, at the sensor's own rate.  No robot, no scale, no
camera: the rig is just the pressure sensor (``build_rig(kinds=("pressure",))``).

Read it top to bottom; each state is one method that does its work and
returns the next state::

    NEW_PERSON ─► (REFILL) ─► GREET ─► UPRIGHT ─► EQUALISE ─► INVERT ─► SETTLE ─► EMPTY_CHECK ─┬─► PROMPT ─► RECORD ─► FINISH_TRIAL ─┐
        ▲                                ▲                                                      │                                   │
        │                                └──────────────────────────────────────────────────────┼───────────────────────────────────┘
        │                                                                                       ▼
        └─────────────────────────────────────────────────────────────── (more people) ◄── EMPTY ─► (all done) DONE

* The person is told what to do before every step through the rig's
  :class:`~squeezelab.assistant.Assistant` (``confirm``): on the real rig a
  prompt in the terminal, answered with Enter; on the simulated rig a
  simulated person does it.  Every prompt is an :class:`Instruction`: its
  text for a person, and what it asks (``kind``) for anyone who reads it as
  data.  The protocol never asks who answers.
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

Ctrl-C ends the trial in progress as ``interrupted`` (its file is kept) and
ends the run.  A stale or lost pressure link ends the trial as ``fault``; once
the sensor is fresh again the person is asked to start over from upright.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from squeezelab.agents.base import Agent
from squeezelab.config import Config
from squeezelab.episodes import (
    PHASE_REGULATE, EpisodeWriter, StepRecord, episode_name, manifest_entry, next_episode_index,
    read_episode, read_manifest, write_manifest,
)
from squeezelab.loop import LiveStats, RunControl
from squeezelab.metrics import DISCARD_S, sigma
from squeezelab.protocols.collect import RunStatus, TrialResult
from squeezelab.protocols.common import bottle_is_empty, close_writer, mean_pressure
from squeezelab.rig import Rig

log = logging.getLogger(__name__)

#: The only device a manual trial needs.
MANUAL_KINDS = ("pressure",)


class Instruction(str):
    """A prompt for the person: the text to show, plus what it asks, as data.

    ``kind`` is one of ``person`` (a new person takes the full bottle),
    ``upright`` (stop squeezing, hold the bottle upright), ``invert`` (turn it
    upside down over the cup, not squeezed), ``squeeze`` (squeeze for
    ``duration_s``, keeping the stream constant), ``empty`` (the bottle is
    empty, put it down) and ``release`` (stop: the run is over).
    """

    kind: str
    person: int
    trial: int
    trial_in_bottle: int
    duration_s: float

    def __new__(cls, text: str, kind: str, person: int, trial: int = -1, trial_in_bottle: int = 0,
                duration_s: float = math.nan) -> "Instruction":
        obj = super().__new__(cls, text)
        obj.kind = kind
        obj.person = person
        obj.trial = trial
        obj.trial_in_bottle = trial_in_bottle
        obj.duration_s = duration_s
        return obj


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


@dataclass
class _LiveHolder:
    """What the live display reads as ``protocol.loop.live``."""

    live: LiveStats


class ManualProtocol:
    """People squeeze the bottle by hand: 10 s trials per person until their bottle is empty."""

    def __init__(
        self,
        cfg: Config,
        rig: Rig,
        agent: Agent,
        out: Path,
        *,
        people: int,
        trials: int | None,
        control: RunControl,
        seed: int,
        on_trial: Callable[[TrialResult], None] | None = None,
    ) -> None:
        if people < 1:
            raise ValueError("manual trials need at least one person")
        self.cfg = cfg
        self.p = cfg.protocol
        self.m = cfg.agents.manual
        self.rig = rig
        self.clock = rig.clock
        self.agent = agent
        self.out = Path(out)
        self.people = people
        self.target_trials = trials
        self.control = control
        self.seed = seed
        self.on_trial = on_trial
        self.status = RunStatus(target_trials=trials, target_bottles=people)
        self.loop = _LiveHolder(LiveStats())
        # Book-keeping across states
        self.next_index = next_episode_index(self.out)
        self.first_person, self.bottle = self._first_person_and_bottle()
        self.person_in_run = 0
        self.trial_in_bottle = 0
        self.p_upright = math.nan
        self.p_inverted = math.nan
        self.writer: EpisodeWriter | None = None
        self.t_origin = math.nan
        self.trial_index = -1
        self.stop_reason: str | None = None
        self.stop_detail = ""
        self.rows = 0
        #: Every state entered, in order (for the log and the tests).
        self.trace: list[ManualState] = []

    @property
    def person(self) -> int:
        return self.first_person + self.person_in_run

    # ------------------------------------------------------------------ driver
    async def run(self) -> RunStatus:
        self.out.mkdir(parents=True, exist_ok=True)
        self._manifest_run()
        handlers = {
            ManualState.NEW_PERSON: self.new_person, ManualState.REFILL: self.refill, ManualState.GREET: self.greet,
            ManualState.UPRIGHT: self.upright, ManualState.EQUALISE: self.equalise, ManualState.INVERT: self.invert,
            ManualState.SETTLE: self.settle, ManualState.EMPTY_CHECK: self.empty_check,
            ManualState.PROMPT: self.prompt, ManualState.RECORD: self.record,
            ManualState.FINISH_TRIAL: self.finish_trial, ManualState.EMPTY: self.empty,
        }
        state = ManualState.NEW_PERSON
        try:
            while state is not ManualState.DONE:
                self.status.state = state  # type: ignore[assignment] - the display reads .value
                self.trace.append(state)
                if self.control.stop_requested and state not in (ManualState.RECORD, ManualState.FINISH_TRIAL):
                    state = await self._stop()
                    continue
                state = await handlers[state]()
        finally:
            if self.writer is not None:
                await self._close_trial(self.stop_reason or "interrupted", self.stop_detail or "run aborted")
        self.trace.append(ManualState.DONE)
        self.status.state = ManualState.DONE  # type: ignore[assignment]
        return self.status

    # ------------------------------------------------------------------ states
    async def new_person(self) -> ManualState:
        self.trial_in_bottle = 0
        self.status.bottle = self.bottle
        # The first person takes the bottle as it is (full); each next one a refilled one.
        return ManualState.REFILL if self.person_in_run > 0 else ManualState.GREET

    async def refill(self) -> ManualState:
        self.status.message = f"refilling the bottle for person {self.person}"
        await self.rig.assistant.refill(self.bottle)
        return ManualState.GREET

    async def greet(self) -> ManualState:
        await self._tell("person", f"Person {self.person_in_run + 1} of {self.people}: take the full bottle. "
                                   f"You will squeeze it in {self.m.trial_s:g} s trials until it is empty")
        return ManualState.UPRIGHT

    async def upright(self) -> ManualState:
        await self._tell("upright", "Stop squeezing and hold the bottle upright, without squeezing it")
        return ManualState.EQUALISE

    async def equalise(self) -> ManualState:
        await self.clock.sleep(self.p.equalise_s)
        self.p_upright = await self._mean_pressure(self.p.average_s)
        return ManualState.INVERT

    async def invert(self) -> ManualState:
        await self._tell("invert", "Turn the bottle upside down over the cup and hold it still, without squeezing")
        return ManualState.SETTLE

    async def settle(self) -> ManualState:
        await self.clock.sleep(self.p.settle_s)
        self.p_inverted = await self._mean_pressure(self.p.average_s)
        return ManualState.EMPTY_CHECK

    async def empty_check(self) -> ManualState:
        empty, self.status.message = bottle_is_empty(self.p_inverted, self.p_upright, self.p.empty_threshold_pa)
        return ManualState.EMPTY if empty else ManualState.PROMPT

    async def prompt(self) -> ManualState:
        self.trial_in_bottle += 1
        self.trial_index = self.next_index
        self.next_index += 1
        st = self.status
        st.trial, st.trial_in_bottle = self.trial_index, self.trial_in_bottle
        st.p_rest, st.p_init = self.p_inverted, self.p_inverted
        await self._tell("squeeze", f"Trial {self.trial_in_bottle}: when ready, squeeze for {self.m.trial_s:g} s, "
                                    f"keeping the stream as constant as you can")
        self._open_trial()
        return ManualState.RECORD

    async def record(self) -> ManualState:
        """Keep every pressure notification for ``trial_s``; the trial starts now (``/time`` = 0)."""
        clock = self.clock
        sensor = self.rig.pressure
        end = self.t_origin + self.m.trial_s
        reason, detail = "timeout", ""
        while True:
            now = clock.now()
            if now >= end:
                break
            await clock.sleep_until(min(end, now + self.m.poll_s))
            self._collect(end)
            if self.control.stop_requested:
                reason, detail = self.control.reason or "interrupted", ""
                break
            if not sensor.healthy():
                reason = "fault"
                detail = "pressure link down" if not sensor.link_up else "pressure stale"
                break
        self._collect(end)
        self.stop_reason, self.stop_detail = reason, detail
        return ManualState.FINISH_TRIAL

    async def finish_trial(self) -> ManualState:
        reason = self.stop_reason or "interrupted"
        await self._close_trial(reason, self.stop_detail)
        if reason == "fault":
            await self._wait_for_sensor()
        if self.control.stop_requested or self._trials_reached():
            return await self._stop()
        return ManualState.UPRIGHT

    async def empty(self) -> ManualState:
        self.status.bottles_done += 1
        self.status.message = f"person {self.person}: bottle empty after {self.trial_in_bottle} trial(s)"
        log.info(self.status.message)
        await self._tell("empty", "The bottle is empty: turn it upright and put it down. Thank you!")
        self.person_in_run += 1
        self.bottle += 1
        if self.person_in_run >= self.people:
            return ManualState.DONE
        return ManualState.NEW_PERSON

    # ------------------------------------------------------------------ helpers
    async def _tell(self, kind: str, text: str) -> None:
        st = self.status
        msg = Instruction(text, kind, person=self.person, trial=self.trial_index,
                          trial_in_bottle=self.trial_in_bottle, duration_s=self.m.trial_s)
        st.message = text
        await self.rig.assistant.confirm(msg)

    def _trials_reached(self) -> bool:
        return self.target_trials is not None and self.status.trials_done >= self.target_trials

    async def _stop(self) -> ManualState:
        await self._tell("release", "Stop squeezing: the run is over")
        return ManualState.DONE

    async def _mean_pressure(self, seconds: float) -> float:
        return await mean_pressure(self.clock, self.rig.pressure.pressure, seconds)

    def _open_trial(self) -> None:
        p_rest = self.p_inverted
        attrs = {
            "sim": self.rig.sim, "agent": self.agent.name, "p_rest": p_rest, "p_init": p_rest,
            "setpoint": math.nan, "bottle": self.bottle, "trial": self.trial_index, "person": self.person,
            "trial_in_bottle": self.trial_in_bottle, "seed": self.seed, "p_upright": self.p_upright,
            "config": self.cfg.to_json(),
            "started_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }
        self.writer = EpisodeWriter(
            self.out / episode_name(self.trial_index), attrs, image_shape=None,
            flush_every=self.cfg.episodes.flush_every, with_gripper=False, with_trigger=False,
        )
        self.rig.pressure.pressure.drain()        # notifications from before the trial are not part of it
        self.t_origin = self.clock.now()
        self.stop_reason, self.stop_detail, self.rows = None, "", 0
        self.loop.live = LiveStats()

    def _collect(self, end: float) -> None:
        """Hand the notifications that arrived since the last call to the writer (up to ``end``)."""
        writer = self.writer
        if writer is None:
            return
        got = [s for s in self.rig.pressure.pressure.drain() if self.t_origin <= s.t <= end]
        if not got:
            return
        live = self.loop.live
        nan4 = (0.0, math.nan, math.nan, math.nan)
        for s in got:
            writer.append(StepRecord(
                t=s.t, phase=PHASE_REGULATE, qpos=None, image=None, pressure=float(s.value), ages=nan4,
                action=None, agent_action=None, command_width=None, tick=s.seq, scheduled=s.t, actual=s.t,
                compute=0.0,
            ))
            if s.t - self.t_origin >= DISCARD_S:
                live.sigma.add(float(s.value))
        writer.add_pressure([s.t for s in got], [float(s.value) for s in got])
        self.rows += len(got)
        live.t = got[-1].t - self.t_origin
        live.pressure = float(got[-1].value)

    async def _close_trial(self, reason: str, detail: str) -> None:
        writer, self.writer = self.writer, None
        if writer is None:
            return
        complete = reason == "timeout"
        rate = self.rows / self.m.trial_s if complete else math.nan
        path = await close_writer(writer, self.status, reason, complete, self.t_origin, fault=detail,
                                  **({"rate_hz": rate} if math.isfinite(rate) else {}))
        result = self._summarise(path, reason, complete, detail)
        self.status.results.append(result)
        self.status.trials_done += 1
        if self.on_trial is not None:
            self.on_trial(result)

    def _summarise(self, path: Path | None, reason: str, complete: bool, detail: str) -> TrialResult:
        sig = dur = math.nan
        steps = 0
        if path is not None:
            ep = read_episode(path, gripper=False)
            sig = sigma(ep.time, ep.pressure)
            dur = float(ep.time[-1]) if len(ep.time) else 0.0
            steps = len(ep.time)
            m = read_manifest(self.out)
            m["trials"] = [t for t in m["trials"] if t.get("file") != path.name]
            entry = manifest_entry(path, {**ep.attrs}, steps, sig)
            entry["person"] = ep.attrs.get("person")
            m["trials"].append(entry)
            write_manifest(self.out, m)
        return TrialResult(
            trial=self.trial_index, bottle=self.bottle, trial_in_bottle=self.trial_in_bottle, file=path,
            stop_reason=reason, complete=complete, duration_s=dur, sigma_pa=sig, flow_g_s=math.nan,
            rmse_g=math.nan, p_rest=self.p_inverted, p_init=self.p_inverted, steps=steps, detail=detail,
        )

    async def _wait_for_sensor(self) -> None:
        """After a fault: wait (on the clock) until the pressure sensor is fresh again."""
        self.status.message = f"fault: {self.stop_detail}; waiting for the pressure sensor"
        log.warning(self.status.message)
        while not self.control.stop_requested:
            if await self.clock.wait_until(self.rig.pressure.healthy, timeout=5.0):
                return

    def _first_person_and_bottle(self) -> tuple[int, int]:
        """Continue the numbering of a dataset folder that already holds trials."""
        m = read_manifest(self.out)
        trials = m.get("trials", [])
        bottles = [t.get("bottle") for t in trials if isinstance(t.get("bottle"), int)]
        people = [t.get("person") for t in trials if isinstance(t.get("person"), int)]
        return max(people, default=-1) + 1, max(bottles, default=-1) + 1

    def _manifest_run(self) -> None:
        m = read_manifest(self.out)
        m["runs"].append({
            "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "agent": self.agent.name, "seed": self.seed, "trials": self.target_trials, "people": self.people,
            "sim": self.rig.sim, "first_trial": self.next_index, "first_bottle": self.bottle,
            "first_person": self.first_person,
        })
        write_manifest(self.out, m)


# ---------------------------------------------------------------------------
# One manual run from start to end (the counterpart of squeezelab.session.run_collection)
# ---------------------------------------------------------------------------


@dataclass
class ManualOutcome:
    status: RunStatus
    interrupted: bool
    sim_seconds: float
    trace: list[ManualState]


async def run_manual(
    cfg: Config,
    out: Path,
    *,
    people: int,
    trials: int | None = None,
    seed: int | None = None,
    console: Any = None,
    live: bool = True,
    setup: Callable[[Rig], None] | None = None,
    on_trial: Callable[[TrialResult], None] | None = None,
) -> ManualOutcome:
    """Run the manual protocol on a rig of just the pressure sensor.  ``setup(rig)``
    may plug extra behaviour into the rig before it starts (the simulated people)."""
    from squeezelab.agents.base import make_agent
    from squeezelab.session import drive, start_rig

    seed = cfg.seed if seed is None else seed
    rig, control = await start_rig(cfg, seed, setup, kinds=MANUAL_KINDS)
    clock = rig.clock
    protocol = ManualProtocol(cfg, rig, make_agent("manual", cfg), out, people=people, trials=trials,
                              control=control, seed=seed, on_trial=on_trial)
    t_start = clock.now()
    status = await drive(protocol, rig, control, console=console, live=live, name="manual-protocol")
    return ManualOutcome(status=status, interrupted=control.stop_requested, sim_seconds=clock.now() - t_start,
                         trace=protocol.trace)
