"""The control loop: observe, decide, command, record -- at a fixed rate.

Each step of :meth:`ControlLoop.run`:

1. waits for the next deadline of the trial's :class:`~squeezelab.clock.Ticker`
   (missed deadlines are skipped and counted, never silently absorbed);
2. reads the latest sample of every sensor with its age, and ends the phase as
   ``fault`` if a sensor is stale or a link is down;
3. checks the phase's stop condition;
4. asks the agent for its move -- a pure function call;
5. sends the move through :class:`~squeezelab.safety.SafeGripper`;
6. hands a :class:`~squeezelab.episodes.StepRecord` (and any new scale and
   pressure samples) to the background writer.

The loop never asks which devices are simulated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from squeezelab.agents.base import Agent, Observation
from squeezelab.clock import Clock, Ticker
from squeezelab.episodes import EpisodeWriter, StepRecord
from squeezelab.metrics import DISCARD_S, RunningStd
from squeezelab.rig import Rig
from squeezelab.safety import SafeGripper, UnsafeAction

NO_FORCES = np.zeros((4, 3), np.float32)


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
    (the writer shifts them to the regulation start when the trial finishes)."""

    def __init__(self, rig: Rig, writer: EpisodeWriter) -> None:
        self.rig = rig
        self.writer = writer
        self.steps = 0
        # Samples from before the trial are not part of it.
        rig.scale.weight.drain()
        rig.pressure.pressure.drain()

    def record(self, rec: StepRecord) -> None:
        self.writer.append(rec)
        self.steps += 1
        self.flush_streams()

    def flush_streams(self) -> None:
        scale = self.rig.scale.weight.drain()
        if scale:
            self.writer.add_scale([s.t for s in scale], [s.value.grams for s in scale],
                                  [s.value.stable for s in scale])
        bottle = self.rig.pressure.pressure.drain()
        if bottle:
            self.writer.add_pressure([s.t for s in bottle], [s.value for s in bottle])


class ControlLoop:
    def __init__(self, rig: Rig, gripper: SafeGripper, clock: Clock, control: RunControl) -> None:
        self.rig = rig
        self.gripper = gripper
        self.clock = clock
        self.control = control
        self.live = LiveStats()

    def _stale(self) -> str | None:
        rig = self.rig
        now = self.clock.now()
        if not rig.pressure.link_up:
            return "pressure link down"
        for name, dev in (("pressure", rig.pressure), ("gripper", rig.gripper), ("tactile", rig.tactile),
                          ("camera", rig.camera)):
            if dev is None:
                continue
            s = dev.streams()[0].latest()
            if s is None:
                return f"no {name} reading yet"
            if now - s.t > dev.stale_after:
                return f"{name} stale ({now - s.t:.2f} s old)"
        return None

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
        end: Callable[[Observation], bool] | None = None,
        sigma_from: float | None = None,
    ) -> PhaseResult:
        """Run ``agent`` until ``stop`` names a stop reason (the trial ends) or
        ``end`` is true (the phase ends, the trial goes on).  ``t_origin`` is the
        clock time that ``Observation.t`` counts from."""
        clock = self.clock
        steps = 0
        live = self.live
        while True:
            tick = await ticker.wait()
            t0 = clock.now()
            w0 = clock.wall()
            if self.control.stop_requested:
                return PhaseResult(self.control.reason or "interrupted", steps)
            stale = self._stale()
            if stale:
                return PhaseResult("fault", steps, stale)
            obs, ages = self.observe(t0 - t_origin)
            reason = stop(obs)
            if reason is not None:
                return PhaseResult(reason, steps)
            if end is not None and end(obs):
                return PhaseResult(None, steps)
            try:
                raw = agent.act(obs)
                raw = float(raw)
            except (TypeError, ValueError) as e:
                return PhaseResult("fault", steps, f"agent returned no number: {e}")
            except Exception as e:  # noqa: BLE001 - an agent bug must not lose the trial
                return PhaseResult("fault", steps, f"agent failed: {type(e).__name__}: {e}")
            try:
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
