"""The data-collection protocol (the paper's control-flow figure) as an explicit state machine.

Read it top to bottom; each state is one method that does its work and
returns the next state::

    GRASP ─► LIFT ─► READ_UPRIGHT ─► INVERT ─► SETTLE ─► REFILL_CHECK ─┬─► PREPARE ─► SQUEEZE ─► REGULATE ─► FINISH_TRIAL
      ▲                                  ▲                            │                                        │
      │                                  │                            └─► EMPTY ─► PLACE ─► REFILL ─┐          ▼
      └──────────────────────────────────┼──────────────────────────────────────────────────────────┘      UPRIGHT
                                         │                                                                    │
                                         └───────────── RELEASE ◄── EQUALISE ◄────────────────────────────────┘
                                                           │
                                                           └─► (run finished) PLACE ─► DONE

* PREPARE takes ``P_rest`` (the inverted, unsqueezed reading from SETTLE), draws
  ``P_init`` uniformly from the window around it, tares the scale and opens the
  trial's file.
* SQUEEZE closes at 5 mm/s until the pressure reaches ``P_init`` (recorded with
  negative ``/time``); REGULATE hands the gripper to the agent at the control
  rate until the scale reads ``S_max``, the opening reaches ``W_min``, or the
  maximum duration passes.
* After each trial the bottle is turned upright (the air equalises), the squeeze
  released and the bottle inverted again; REFILL_CHECK compares the pressure
  inverted with the one read upright: equal means empty.

Ctrl-C (``RunControl.request_stop``) ends the trial in progress as
``interrupted`` (its file is kept), releases the squeeze and ends the run.
A fault (stale sensor, link down, unsafe action) ends the trial as ``fault``;
the protocol releases the squeeze and, once every sensor is fresh again,
carries on with the next trial.
"""

from __future__ import annotations

import enum
import json
import logging
import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import numpy as np

from squeezelab.agents.base import Agent, Observation, TrialContext
from squeezelab.agents.constant import ConstantSpeedAgent
from squeezelab.config import Config
from squeezelab.episodes import (
    PHASE_REGULATE, PHASE_SQUEEZE, EpisodeWriter, episode_name, manifest_entry, next_episode_index,
    read_episode, read_manifest, write_manifest,
)
from squeezelab.loop import ControlLoop, Recorder, RunControl
from squeezelab.metrics import DISCARD_S, scale_fit, sigma
from squeezelab.protocols.common import bottle_is_empty, close_writer, mean_pressure
from squeezelab.rig import Rig
from squeezelab.safety import SafeGripper

log = logging.getLogger(__name__)


class State(enum.Enum):
    GRASP = "grasp"
    LIFT = "lift"
    READ_UPRIGHT = "read upright"
    INVERT = "invert"
    SETTLE = "settle"
    REFILL_CHECK = "refill check"
    PREPARE = "prepare"
    SQUEEZE = "squeeze to P_init"
    REGULATE = "regulate"
    FINISH_TRIAL = "finish trial"
    UPRIGHT = "upright"
    EQUALISE = "equalise"
    RELEASE = "release"
    EMPTY = "empty"
    PLACE = "place"
    REFILL = "refill"
    DONE = "done"


@dataclass
class TrialResult:
    trial: int
    bottle: int
    trial_in_bottle: int
    file: Path | None
    stop_reason: str
    complete: bool
    duration_s: float
    sigma_pa: float
    flow_g_s: float
    rmse_g: float
    p_rest: float
    p_init: float
    steps: int
    detail: str = ""


@dataclass
class RunStatus:
    """Shared with the live display (read-only there)."""

    state: State = State.GRASP
    trial: int = 0
    bottle: int = 0
    trial_in_bottle: int = 0
    trials_done: int = 0
    bottles_done: int = 0
    target_trials: int | None = None
    target_bottles: int | None = None
    p_rest: float = math.nan
    p_init: float = math.nan
    setpoint: float = math.nan
    message: str = ""
    results: list[TrialResult] = field(default_factory=list)
    history: list[State] = field(default_factory=list)    # every state entered, in order


class CollectProtocol:
    def __init__(
        self,
        cfg: Config,
        rig: Rig,
        agent: Agent,
        out: Path,
        *,
        trials: int | None,
        bottles: int | None,
        control: RunControl,
        seed: int,
        agent_attrs: dict[str, Any] | None = None,
        p_init_mode: str | None = None,
        on_trial: Callable[[TrialResult], None] | None = None,
    ) -> None:
        if trials is None and bottles is None:
            raise ValueError("give the number of trials, of bottles, or both")
        self.cfg = cfg
        self.p = cfg.protocol
        self.rig = rig
        self.clock = rig.clock
        self.agent = agent
        self.out = Path(out)
        self.control = control
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5157]))
        self.seed = seed
        self.agent_attrs = dict(agent_attrs or {})
        self.p_init_mode = p_init_mode or self.p.p_init
        self.on_trial = on_trial
        self.period = 1.0 / self.p.rate_hz
        self.gripper = SafeGripper(rig.gripper, cfg.safety, self.period)
        self.loop = ControlLoop(rig, self.gripper, self.clock, control)
        self.status = RunStatus(target_trials=trials, target_bottles=bottles)
        self.target_trials = trials
        self.target_bottles = bottles
        # Book-keeping across states
        self.p_upright = math.nan
        self.p_inverted = math.nan
        self.next_index = next_episode_index(self.out)
        self.bottle = self._first_bottle()
        self.trial_in_bottle = 0
        self.writer: EpisodeWriter | None = None
        self.recorder: Recorder | None = None
        self.context: TrialContext | None = None
        self.t_origin = math.nan
        self.trial_start = math.nan
        self.ticker = None
        self.stop_reason: str | None = None
        self.stop_detail = ""
        self.steps = 0

    # ------------------------------------------------------------------ driver
    async def run(self) -> RunStatus:
        self.out.mkdir(parents=True, exist_ok=True)
        self._manifest_run()
        handlers = {
            State.GRASP: self.grasp, State.LIFT: self.lift, State.READ_UPRIGHT: self.read_upright,
            State.INVERT: self.invert, State.SETTLE: self.settle, State.REFILL_CHECK: self.refill_check,
            State.PREPARE: self.prepare, State.SQUEEZE: self.squeeze, State.REGULATE: self.regulate,
            State.FINISH_TRIAL: self.finish_trial, State.UPRIGHT: self.upright, State.EQUALISE: self.equalise,
            State.RELEASE: self.release, State.EMPTY: self.empty, State.PLACE: self.place,
            State.REFILL: self.refill,
        }
        state = State.GRASP
        try:
            while state is not State.DONE:
                self.status.state = state
                self.status.history.append(state)
                if self.control.stop_requested and state not in (State.FINISH_TRIAL,):
                    state = await self._stop_safely()
                    continue
                state = await handlers[state]()
            self.status.state = State.DONE
            self.status.history.append(State.DONE)
        finally:
            # Whatever happened, a trial file in progress is finished and kept.
            if self.writer is not None:
                await self._close_trial(self.stop_reason or "interrupted", self.stop_detail or "run aborted")
        return self.status

    # ------------------------------------------------------------------ states
    async def grasp(self) -> State:
        await self.gripper.move_to(self.p.open_width_mm, self.cfg.safety.max_speed_mm_s)
        await self.rig.arm.move("grasp")
        await self.gripper.move_to(self.p.grasp_width_mm, 10.0)
        return State.LIFT

    async def lift(self) -> State:
        await self.rig.arm.move("above_scale")
        return State.READ_UPRIGHT

    async def read_upright(self) -> State:
        self.p_upright = await self._mean_pressure(self.p.average_s)
        return State.INVERT

    async def invert(self) -> State:
        await self.rig.arm.move("inverted")
        return State.SETTLE

    async def settle(self) -> State:
        await self.clock.sleep(self.p.settle_s)
        self.p_inverted = await self._mean_pressure(self.p.average_s)
        return State.REFILL_CHECK

    async def refill_check(self) -> State:
        empty, self.status.message = bottle_is_empty(self.p_inverted, self.p_upright, self.p.empty_threshold_pa)
        return State.EMPTY if empty else State.PREPARE

    async def prepare(self) -> State:
        p_rest = self.p_inverted
        lo, hi = self.p.p_init_window_pa
        p_init = p_rest + (float(self.rng.uniform(lo, hi)) if self.p_init_mode == "random" else 0.0)
        self.trial_in_bottle += 1
        index = self.next_index
        self.next_index += 1
        self.context = TrialContext(
            trial=index, bottle=self.bottle, p_rest=p_rest, p_init=p_init, control_period=self.period,
            w_min=self.cfg.safety.w_min_mm, w_grasp=self.p.grasp_width_mm, seed=self.seed,
        )
        st = self.status
        st.trial, st.bottle, st.trial_in_bottle = index, self.bottle, self.trial_in_bottle
        st.p_rest, st.p_init = p_rest, p_init
        st.setpoint = getattr(self.agent, "setpoint_offset", math.nan) + p_rest
        await self.rig.scale.tare()
        cam = self.rig.camera
        attrs = {
            "sim": self.rig.sim, "agent": self.agent.name, "p_rest": p_rest, "p_init": p_init,
            "setpoint": st.setpoint, "bottle": self.bottle, "trial": index,
            "trial_in_bottle": self.trial_in_bottle, "seed": self.seed, "rate_hz": self.p.rate_hz,
            "p_upright": self.p_upright, "config": self.cfg.to_json(),
            "started_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            **self.agent_attrs,
        }
        self.writer = EpisodeWriter(
            self.out / episode_name(index), attrs,
            image_shape=(cam.height, cam.width) if cam is not None else None,
            compression=self.cfg.episodes.image_compression, flush_every=self.cfg.episodes.flush_every,
            with_trigger=self.rig.trigger is not None,
            frames_per_write=1 if self.clock.realtime else None,
        )
        self.recorder = Recorder(self.rig, self.writer)
        self.gripper.sync_target()
        self.stop_reason, self.stop_detail, self.steps = None, "", 0
        self.loop.live.sigma = type(self.loop.live.sigma)()
        self.ticker = self.clock.ticker(self.p.rate_hz)
        self.trial_start = self.clock.now()
        self.t_origin = self.trial_start
        return State.SQUEEZE

    async def squeeze(self) -> State:
        ctx = self.context
        assert ctx is not None
        latest = self.rig.pressure.pressure.latest()
        if latest is not None and latest.value >= ctx.p_init:
            return State.REGULATE             # already there: start from rest
        # The protocol's own squeeze: a constant closing speed until P_init is reached.
        squeezer = ConstantSpeedAgent(self.p.squeeze_speed_mm_s)
        squeezer.reset(ctx)
        res = await self.loop.run(
            squeezer, self.ticker, phase=PHASE_SQUEEZE, t_origin=self.trial_start,
            stop=self._trial_stop, end=lambda o: o.pressure >= ctx.p_init,
            recorder=self.recorder if self.p.record_squeeze else None,
        )
        self.steps += res.steps
        if res.stop is not None:
            self.stop_reason, self.stop_detail = res.stop, res.detail
            return State.FINISH_TRIAL
        return State.REGULATE

    async def regulate(self) -> State:
        ctx = self.context
        assert ctx is not None
        # /time counts from the first regulation step's deadline.
        self.t_origin = self.ticker.next_deadline
        self.agent.reset(ctx)
        res = await self.loop.run(
            self.agent, self.ticker, phase=PHASE_REGULATE, t_origin=self.t_origin,
            stop=self._trial_stop, recorder=self.recorder, sigma_from=DISCARD_S,
        )
        self.steps += res.steps
        self.stop_reason, self.stop_detail = res.stop or "timeout", res.detail
        return State.FINISH_TRIAL

    async def finish_trial(self) -> State:
        reason = self.stop_reason or "interrupted"
        await self._close_trial(reason, self.stop_detail)
        if reason == "fault":
            await self._recover_from_fault()
        if self.control.stop_requested:
            return await self._stop_safely()
        return State.UPRIGHT

    async def upright(self) -> State:
        await self.rig.arm.move("upright")
        return State.EQUALISE

    async def equalise(self) -> State:
        await self.clock.sleep(self.p.equalise_s)
        self.p_upright = await self._mean_pressure(self.p.average_s)
        return State.RELEASE

    async def release(self) -> State:
        await self.gripper.move_to(self.p.grasp_width_mm, 10.0)
        if self._run_finished():
            return State.PLACE
        return State.INVERT

    async def empty(self) -> State:
        self.status.bottles_done += 1
        self.status.message = f"bottle {self.bottle} empty after {self.trial_in_bottle} trial(s)"
        log.info(self.status.message)
        if self.rig.arm is not None:
            await self.rig.arm.move("upright")
        await self.gripper.move_to(self.p.grasp_width_mm, 10.0)
        return State.PLACE

    async def place(self) -> State:
        await self.rig.arm.move("holder")
        await self.gripper.move_to(self.p.open_width_mm, self.cfg.safety.max_speed_mm_s)
        if self._run_finished() or self.control.stop_requested:
            return State.DONE
        return State.REFILL

    async def refill(self) -> State:
        self.status.message = f"refilling bottle {self.bottle}"
        await self.rig.assistant.refill(self.bottle)
        self.bottle += 1
        self.trial_in_bottle = 0
        return State.GRASP

    # ------------------------------------------------------------------ helpers
    def _run_finished(self) -> bool:
        st = self.status
        if self.target_trials is not None and st.trials_done >= self.target_trials:
            return True
        if self.target_bottles is not None and st.bottles_done >= self.target_bottles:
            return True
        return False

    def _trial_stop(self, obs: Observation) -> str | None:
        w = self.rig.scale.weight.latest()
        if w is not None and w.value.grams >= self.p.s_max_g:
            return "scale"
        if self.gripper.at_w_min():
            return "w_min"
        if self.clock.now() - self.t_origin >= self.p.max_duration_s:
            return "timeout"
        return None

    async def _mean_pressure(self, seconds: float) -> float:
        return await mean_pressure(self.clock, self.rig.pressure.pressure, seconds)

    async def _close_trial(self, reason: str, detail: str) -> None:
        writer, self.writer = self.writer, None
        if writer is None:
            return
        assert self.recorder is not None
        self.recorder.flush_streams()
        complete = reason in ("scale", "w_min", "timeout")
        path = await close_writer(writer, self.status, reason, complete, self.t_origin, fault=detail,
                                  overruns=self.ticker.overruns if self.ticker else 0)
        result = self._summarise(path, reason, complete, detail)
        self.status.results.append(result)
        self.status.trials_done += 1
        if self.on_trial is not None:
            self.on_trial(result)

    def _summarise(self, path: Path | None, reason: str, complete: bool, detail: str) -> TrialResult:
        ctx = self.context
        sig = flow = rmse = dur = math.nan
        steps = 0
        if path is not None:
            ep = read_episode(path, gripper=False)
            sig = sigma(ep.time, ep.pressure)
            fit = scale_fit(ep.scale_time, ep.scale_weight)
            flow, rmse = fit.slope, fit.rmse
            dur = float(ep.time[-1]) if len(ep.time) else 0.0
            steps = len(ep.time)
            m = read_manifest(self.out)
            m["trials"] = [t for t in m["trials"] if t.get("file") != path.name]
            m["trials"].append(manifest_entry(path, {**ep.attrs}, steps, sig))
            write_manifest(self.out, m)
        return TrialResult(
            trial=ctx.trial if ctx else -1, bottle=self.bottle, trial_in_bottle=self.trial_in_bottle,
            file=path, stop_reason=reason, complete=complete, duration_s=dur, sigma_pa=sig, flow_g_s=flow,
            rmse_g=rmse, p_rest=ctx.p_rest if ctx else math.nan, p_init=ctx.p_init if ctx else math.nan,
            steps=steps, detail=detail,
        )

    async def _recover_from_fault(self) -> None:
        """Release the squeeze and wait (safely) until every sensor is fresh again.

        After ``protocol.fault_wait_s`` without recovery the run ends (as if
        Ctrl-C had been pressed), with the reason in the status message."""
        self.status.message = f"fault: {self.stop_detail}; releasing and waiting for the sensors"
        log.warning(self.status.message)
        try:
            await self.gripper.move_to(self.p.grasp_width_mm, 10.0, timeout=5.0)
        except Exception as e:  # noqa: BLE001
            log.error("could not release the squeeze: %s", e)
        if await self.clock.wait_until(lambda: self.control.stop_requested or self.loop._stale() is None,
                                       timeout=self.p.fault_wait_s, poll=0.25):
            return
        self.status.message = f"giving up after {self.p.fault_wait_s:.0f} s: {self.loop._stale()}"
        log.error(self.status.message)
        self.control.request_stop("fault")

    async def _stop_safely(self) -> State:
        """Ctrl-C (or a fault that does not clear): release the squeeze and end the
        run; the bottle stays in the fingers."""
        if self.control.reason == "interrupted":
            self.status.message = "stopping: releasing the squeeze"
        try:
            await self.rig.gripper.stop()
            await self.gripper.move_to(self.p.grasp_width_mm, 10.0, timeout=5.0)
        except Exception as e:  # noqa: BLE001
            log.error("could not release the squeeze: %s", e)
        return State.DONE

    def _first_bottle(self) -> int:
        m = read_manifest(self.out)
        bottles = [t.get("bottle") for t in m.get("trials", []) if isinstance(t.get("bottle"), int)]
        return max(bottles, default=-1) + 1

    def _manifest_run(self) -> None:
        m = read_manifest(self.out)
        m["runs"].append({
            "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "agent": self.agent.name, "seed": self.seed, "trials": self.target_trials,
            "bottles": self.target_bottles, "sim": self.rig.sim, "first_trial": self.next_index,
            "first_bottle": self.bottle, **{k: v for k, v in self.agent_attrs.items() if isinstance(v, (str, int, float))},
        })
        write_manifest(self.out, m)
