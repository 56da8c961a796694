"""The control loop: observe, decide, command, record -- at a fixed rate.

Each step of :meth:`ControlLoop.run`:

1. waits for the next deadline of the trial's :class:`~squeezelab.clock.Ticker`
   (missed deadlines are skipped and counted, never silently absorbed);
2. asks :meth:`~squeezelab.devices.Device.health` of exactly the devices that
   the agent and the protocol state need (``needs``), and ends the phase as
   ``fault`` -- with the device and the reason -- if one of them is stale, its
   link is down or its driver reports a fault; a trial file that can no longer
   be written ends it too;
3. checks the phase's stop condition;
4. asks the agent for its move -- a pure function call.  An agent that computes
   for a while (a policy's forward pass: ``runs_off_loop = True``) is called in a
   worker thread, so the sensors keep publishing, correctly time-stamped, while
   it runs; if its answer misses the step's deadline the step is a counted
   overrun and the previous command holds (no move), never a frozen loop;
5. sends the move through :class:`~squeezelab.safety.SafeGripper`;
6. hands a :class:`~squeezelab.episodes.StepRecord` (and any new scale and
   pressure samples) to the background writer.

The loop never asks which devices are simulated.
"""

from __future__ import annotations

import asyncio
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from squeezelab.agents.base import Agent, Observation
from squeezelab.clock import Clock, Ticker
from squeezelab.episodes import TACTILE_SHAPE, EpisodeWriter, StepRecord
from squeezelab.metrics import RunningStd
from squeezelab.rig import Rig
from squeezelab.safety import SafeGripper, UnsafeAction

NO_FORCES = np.zeros(TACTILE_SHAPE, np.float32)


class RunControl:
    """Cross-task requests: Ctrl-C asks the run to stop after the current step."""

    def __init__(self) -> None:
        self.stop_requested = False
        self.reason = ""

    def request_stop(self, reason: str = "interrupted") -> None:
        self.stop_requested = True
        self.reason = reason


@dataclass
class PhaseResult:
    stop: str | None          # None: the phase ended normally (e.g. P_init reached)
    steps: int
    detail: str = ""


@dataclass
class LiveStats:
    """What the live display shows about the trial in progress."""

    t: float = math.nan
    pressure: float = math.nan
    width: float = math.nan
    weight: float = math.nan
    action: float = math.nan
    sigma: RunningStd = field(default_factory=RunningStd)


class Recorder:
    """Turns steps into records for one trial's writer; times are raw clock times
    (the writer shifts them to the regulation start when the trial finishes).

    ``observer`` (optional) sees every record too (a live view); it must not block."""

    def __init__(self, rig: Rig, writer: EpisodeWriter, observer: Any = None) -> None:
        self.rig = rig
        self.writer = writer
        self.observer = observer
        self.steps = 0
        # Samples from before the trial are not part of it.
        rig.scale.weight.drain()
        rig.pressure.pressure.drain()

    def record(self, rec: StepRecord) -> None:
        self.writer.append(rec)
        self.steps += 1
        self.flush_streams()
        if self.observer is not None:
            self.observer.step(rec)

    def flush_streams(self) -> None:
        scale = self.rig.scale.weight.drain()
        if scale:
            self.writer.add_scale([s.t for s in scale], [s.value.grams for s in scale],
                                  [s.value.stable for s in scale])
            if self.observer is not None and hasattr(self.observer, "scale"):
                self.observer.scale([s.t for s in scale], [s.value.grams for s in scale])
        bottle = self.rig.pressure.pressure.drain()
        if bottle:
            self.writer.add_pressure([s.t for s in bottle], [s.value for s in bottle])


def unhealthy(rig: Rig, needs: Iterable[str]) -> str | None:
    """The first of the ``needs`` devices that cannot be trusted, as 'kind: reason'; None if all can.

    A needed device the rig does not have counts as a fault too."""
    devices = rig.devices()
    for kind in needs:
        dev = devices.get(kind)
        if dev is None:
            return f"{kind}: not part of this rig"
        problem = dev.health()
        if problem is not None:
            return f"{kind} {problem}"
    return None


def needs_of(agent: Agent, protocol_needs: Iterable[str]) -> tuple[str, ...]:
    """The devices one phase needs: the protocol state's plus the agent's own (``Agent.needs``)."""
    out = list(dict.fromkeys(protocol_needs))
    for k in getattr(agent, "needs", ()):
        if k not in out:
            out.append(k)
    return tuple(out)


class PolicyWorker:
    """Runs an agent's ``act`` in one worker thread (for agents with ``runs_off_loop``).

    At most one computation is in flight.  Each step (:meth:`act`) starts one
    from the step's observation and waits for it until ``deadline``.  When it is
    not ready in time the step is an overrun: it applies the previous step's
    late answer if that one has arrived meanwhile (a step late, as a slow
    controller would), else it holds the previous command (None).  A step that
    finds the previous computation still running holds too, and starts none."""

    def __init__(self) -> None:
        self._pool: ThreadPoolExecutor | None = None
        self._pending: asyncio.Future | None = None
        self.late = 0            # answers that missed their step
        self.applied_late = 0    # late answers applied one step (or more) late
        self.busy_skips = 0      # steps that found the previous computation still running

    async def act(self, clock: Clock, agent: Agent, obs: Observation, deadline: float) -> tuple[float | None, bool]:
        """(action or None, on time?)."""
        late_answer = None
        if self._pending is not None:
            if not self._pending.done():
                self.busy_skips += 1
                return None, False
            fut, self._pending = self._pending, None
            late_answer = fut.result()          # an exception here is the agent's failure
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        fut = asyncio.wrap_future(self._pool.submit(agent.act, obs))
        if await clock.wait_for_future(fut, deadline):
            return fut.result(), True
        self.late += 1
        self._pending = fut
        if late_answer is not None:
            self.applied_late += 1
        return late_answer, False

    @staticmethod
    def _drop(fut: asyncio.Future) -> None:
        if not fut.cancelled():
            fut.exception()      # retrieved: a late failure is not reported as "never retrieved"

    async def settle(self, timeout: float = 10.0) -> None:
        """Wait (bounded) for a computation still in flight, so that ``reset`` never races it."""
        fut, self._pending = self._pending, None
        if fut is not None:
            try:
                await asyncio.wait_for(asyncio.shield(fut), timeout)
            except (asyncio.TimeoutError, Exception):  # noqa: BLE001 - the answer is dropped anyway
                pass
            if fut.done():
                self._drop(fut)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


class ControlLoop:
    def __init__(self, rig: Rig, gripper: SafeGripper, clock: Clock, control: RunControl) -> None:
        self.rig = rig
        self.gripper = gripper
        self.clock = clock
        self.control = control
        self.live = LiveStats()
        self.worker = PolicyWorker()
        #: steps whose action missed its deadline (the previous command held)
        self.held = 0

    def health(self, needs: Iterable[str]) -> str | None:
        """None when every device in ``needs`` can be trusted, else the first problem."""
        return unhealthy(self.rig, needs)

    def observe(self, t_phase: float) -> tuple[Observation, tuple[float, float, float, float]]:
        rig = self.rig
        now = self.clock.now()
        p = rig.pressure.pressure.latest()
        g = rig.gripper.width.latest()
        f = rig.tactile.forces.latest()
        img = rig.camera.frames.latest() if rig.camera is not None else None
        trig = rig.trigger.value.latest() if rig.trigger is not None else None
        ages = (
            now - p.t if p else math.inf,
            now - g.t if g else math.inf,
            now - f.t if f else math.inf,
            now - img.t if img else math.nan,
        )
        obs = Observation(
            t=t_phase,
            width=g.value if g else math.nan,
            tactile=f.value if f else NO_FORCES,
            pressure=p.value if p else math.nan,
            image=img.value if img else None,
            trigger=trig.value if trig else None,
            command_width=self.gripper.target,
        )
        return obs, ages

    async def run(
        self,
        agent: Agent,
        ticker: Ticker,
        *,
        phase: int,
        t_origin: float,
        stop: Callable[[Observation], str | None],
        recorder: Recorder | None,
        needs: Iterable[str],
        end: Callable[[Observation], bool] | None = None,
        sigma_from: float | None = None,
    ) -> PhaseResult:
        """Run ``agent`` until ``stop`` names a stop reason (the trial ends) or
        ``end`` is true (the phase ends, the trial goes on).  ``t_origin`` is the
        clock time that ``Observation.t`` counts from; ``needs`` names the devices
        the protocol state needs (the agent's own ``needs`` are added)."""
        clock = self.clock
        steps = 0
        live = self.live
        needed = needs_of(agent, needs)
        off_loop = bool(getattr(agent, "runs_off_loop", False))
        while True:
            tick = await ticker.wait()
            t0 = clock.now()
            w0 = clock.wall()
            if self.control.stop_requested:
                why = self.control.reason or "interrupted"
                return PhaseResult("fault" if why == "fault" else "interrupted", steps,
                                   "" if why == "interrupted" else why)
            problem = self.health(needed)
            if problem:
                return PhaseResult("fault", steps, problem)
            if recorder is not None and recorder.writer.failed:
                # one line: the disk's reason, or "the writer cannot keep up: N chunks behind"
                return PhaseResult("fault", steps, recorder.writer.failure or "the trial file could not be written")
            obs, ages = self.observe(t0 - t_origin)
            reason = stop(obs)
            if reason is not None:
                return PhaseResult(reason, steps)
            if end is not None and end(obs):
                return PhaseResult(None, steps)
            try:
                on_time = True
                if off_loop:
                    # The command must be out before the next deadline; a tenth of the period is its margin.
                    answer, on_time = await self.worker.act(clock, agent, obs,
                                                            ticker.next_deadline - 0.1 * ticker.period)
                else:
                    answer = agent.act(obs)
                held = off_loop and answer is None
                raw = math.nan if held else float(answer)
            except (TypeError, ValueError) as e:
                return PhaseResult("fault", steps, f"agent returned no number: {e}")
            except Exception as e:  # noqa: BLE001 - an agent bug must not lose the trial
                return PhaseResult("fault", steps, f"agent failed: {type(e).__name__}: {e}")
            try:
                if not on_time:
                    ticker.count_overrun()          # this step's own answer missed its deadline
                if held:
                    # No answer at all: the previous command holds.
                    self.held += 1
                    move = await self.gripper.step(0.0)
                else:
                    move = await self.gripper.step(raw)
            except UnsafeAction as e:
                return PhaseResult("fault", steps, str(e))
            steps += 1
            live.t = obs.t
            live.pressure = obs.pressure
            live.width = obs.width
            live.action = move.applied
            if sigma_from is not None and obs.t >= sigma_from:
                live.sigma.add(obs.pressure)
            if recorder is not None:
                recorder.record(StepRecord(
                    t=t0, phase=phase, qpos=obs.state, image=obs.image, pressure=obs.pressure, ages=ages,
                    action=move.applied, agent_action=raw, command_width=move.target, tick=tick.index,
                    scheduled=tick.scheduled, actual=tick.actual, compute=clock.wall() - w0,
                    trigger=obs.trigger,
                ))
            w = self.rig.scale.weight.latest()
            if w is not None:
                live.weight = w.value.grams
