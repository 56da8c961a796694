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

The same flow as the transition table the driver enforces
(:attr:`CollectProtocol.TRANSITIONS`; a test checks this text against it)::

    GRASP        -> LIFT
    LIFT         -> READ_UPRIGHT
    READ_UPRIGHT -> INVERT
    INVERT       -> SETTLE
    SETTLE       -> REFILL_CHECK
    REFILL_CHECK -> PREPARE | EMPTY
    PREPARE      -> SQUEEZE
    SQUEEZE      -> REGULATE | FINISH_TRIAL
    REGULATE     -> FINISH_TRIAL
    FINISH_TRIAL -> UPRIGHT | DONE
    UPRIGHT      -> EQUALISE
    EQUALISE     -> RELEASE
    RELEASE      -> PLACE | INVERT
    EMPTY        -> PLACE
    PLACE        -> DONE | REFILL
    REFILL       -> GRASP

* PREPARE takes ``P_rest`` (the inverted, unsqueezed reading from SETTLE), draws
  ``P_init`` uniformly from the window around it (or starts from rest, as the
  agent asks: ``Agent.p_init``), tares the scale and opens the trial's file.
* SQUEEZE closes at 5 mm/s until the pressure reaches ``P_init`` (recorded with
  negative ``/time``); REGULATE hands the gripper to the agent at the control
  rate until the scale reads ``S_max``, the opening reaches ``W_min``, or the
  maximum duration passes.  Both check, every step, the health of the devices
  they need (:data:`TRIAL_NEEDS` and the agent's own ``needs``).
* After each trial the bottle is turned upright (the air equalises), the squeeze
  released and the bottle inverted again; REFILL_CHECK compares the pressure
  inverted with the one read upright: equal means empty.

A stop request (Ctrl-C, SIGTERM, SIGHUP, or a trial file that could not be
written) ends the trial in progress as ``interrupted`` (its file is kept) and
brings the rig to the safe state: squeeze released, bottle upright, placed in
its holder, fingers open.  A fault (a needed device unhealthy, an unsafe or
non-numeric action) ends the trial as ``fault``; the protocol releases the
squeeze and, once every device is healthy again, carries on with the next trial.
"""

from __future__ import annotations

import enum
import logging
import math
from typing import Any, Callable

import numpy as np

from squeezelab.agents.base import Agent, Observation, TrialContext
from squeezelab.agents.constant import ConstantSpeedAgent
from squeezelab.config import Config
from squeezelab.dataset import Dataset
from squeezelab.episodes import PHASE_REGULATE, PHASE_SQUEEZE
from squeezelab.loop import ControlLoop, Recorder, RunControl
from squeezelab.metrics import DISCARD_S
from squeezelab.protocols.base import RunStatus, TrialProtocol, TrialResult
from squeezelab.protocols.common import bottle_is_empty, mean_pressure
from squeezelab.rig import Rig
from squeezelab.safety import SafeGripper

log = logging.getLogger(__name__)

__all__ = ["CollectProtocol", "RunStatus", "State", "TrialResult", "TRIAL_NEEDS"]

#: What a robot trial needs healthy at every step, whatever the agent: the bottle's
#: pressure (recorded, scored), the scale (the 25 g stop), the gripper and the arm
#: holding the bottle, and the sensors the dataset records for learning.
TRIAL_NEEDS = ("pressure", "scale", "gripper", "arm", "tactile", "camera")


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


S = State


class CollectProtocol(TrialProtocol):
    State = State
    START = S.GRASP
    DONE = S.DONE
    TRANSITIONS = {
        S.GRASP: (S.LIFT,),
        S.LIFT: (S.READ_UPRIGHT,),
        S.READ_UPRIGHT: (S.INVERT,),
        S.INVERT: (S.SETTLE,),
        S.SETTLE: (S.REFILL_CHECK,),
        S.REFILL_CHECK: (S.PREPARE, S.EMPTY),
        S.PREPARE: (S.SQUEEZE,),
        S.SQUEEZE: (S.REGULATE, S.FINISH_TRIAL),
        S.REGULATE: (S.FINISH_TRIAL,),
        S.FINISH_TRIAL: (S.UPRIGHT, S.DONE),
        S.UPRIGHT: (S.EQUALISE,),
        S.EQUALISE: (S.RELEASE,),
        S.RELEASE: (S.PLACE, S.INVERT),
        S.EMPTY: (S.PLACE,),
        S.PLACE: (S.DONE, S.REFILL),
        S.REFILL: (S.GRASP,),
    }
    FINISHING = frozenset({S.FINISH_TRIAL})
    STOP_TARGETS = (S.DONE,)
    COMPLETE_REASONS = ("scale", "w_min", "timeout")

    def __init__(
        self,
        cfg: Config,
        rig: Rig,
        agent: Agent,
        dataset: Dataset,
        *,
        trials: int | None,
        bottles: int | None,
        control: RunControl,
        seed: int,
        agent_attrs: dict[str, Any] | None = None,
        on_trial: Callable[[TrialResult], None] | None = None,
        observer: Any = None,
    ) -> None:
        if trials is None and bottles is None:
            raise ValueError("give the number of trials, of bottles, or both")
        super().__init__(cfg, rig, agent, dataset, control=control, seed=seed, target_trials=trials,
                         target_bottles=bottles, on_trial=on_trial, observer=observer)
        # The run's draws of P_init: from its seed (already mixed with its first trial's
        # index by the session when the dataset held trials before: squeezelab.dataset.run_seed).
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5157]))
        self.agent_attrs = dict(agent_attrs or {})
        self.period = 1.0 / self.p.rate_hz
        self.w_grasp = cfg.grasp_width_mm
        self.gripper = SafeGripper(rig.gripper, cfg.safety, self.period)
        self.loop = ControlLoop(rig, self.gripper, self.clock, control)
        self.live = self.loop.live
        self.needs = tuple(k for k in TRIAL_NEEDS if k in rig.devices())
        # Book-keeping across states
        self.p_upright = math.nan
        self.p_inverted = math.nan
        self.bottle = dataset.first_group("bottle")
        self.status.bottle = self.bottle
        self.trial_in_bottle = 0
        self.recorder: Recorder | None = None
        self.context: TrialContext | None = None
        self.trial_start = math.nan
        self.ticker = None
        self.steps = 0

    # ------------------------------------------------------------------ states
    async def grasp(self) -> State:
        await self.gripper.move_to(self.p.open_width_mm, self.cfg.safety.max_speed_mm_s)
        await self.rig.arm.move("grasp")
        await self.gripper.move_to(self.w_grasp, 10.0)
        return S.LIFT

    async def lift(self) -> State:
        await self.rig.arm.move("above_scale")
        return S.READ_UPRIGHT

    async def read_upright(self) -> State:
        self.p_upright = await self._mean_pressure(self.p.average_s)
        return S.INVERT

    async def invert(self) -> State:
        await self.rig.arm.move("inverted")
        return S.SETTLE

    async def settle(self) -> State:
        await self.clock.sleep(self.p.settle_s)
        self.p_inverted = await self._mean_pressure(self.p.average_s)
        return S.REFILL_CHECK

    async def refill_check(self) -> State:
        empty, self.status.message = bottle_is_empty(self.p_inverted, self.p_upright, self.p.empty_threshold_pa)
        return S.EMPTY if empty else S.PREPARE

    async def prepare(self) -> State:
        p_rest = self.p_inverted
        lo, hi = self.p.p_init_window_pa
        p_init = p_rest + (float(self.rng.uniform(lo, hi)) if self.agent.p_init == "random" else 0.0)
        self.trial_in_bottle += 1
        index = self.next_trial()
        self.context = TrialContext(
            trial=index, bottle=self.bottle, p_rest=p_rest, p_init=p_init, control_period=self.period,
            w_min=self.cfg.safety.w_min_mm, w_grasp=self.w_grasp, seed=self.seed,
        )
        st = self.status
        st.trial, st.bottle, st.trial_in_bottle = index, self.bottle, self.trial_in_bottle
        st.p_rest, st.p_init = p_rest, p_init
        st.setpoint = self.agent.setpoint_offset + p_rest
        await self.rig.scale.tare()
        cam = self.rig.camera
        writer = self.open_trial(
            {"p_rest": p_rest, "p_init": p_init, "setpoint": st.setpoint, "bottle": self.bottle,
             "trial_in_bottle": self.trial_in_bottle, "rate_hz": self.p.rate_hz, "p_upright": self.p_upright,
             **self.agent_attrs},
            image_shape=(cam.height, cam.width) if cam is not None else None,
            with_trigger=self.rig.trigger is not None,
            frames_per_write=1 if self.clock.realtime else None,
        )
        self.recorder = Recorder(self.rig, writer, self.observer)
        self.gripper.sync_target()
        self.steps = 0
        self.loop.live = self.live          # the trial's fresh statistics (open_trial made them)
        self.ticker = self.clock.ticker(self.p.rate_hz)
        self.trial_start = self.clock.now()
        self.t_origin = self.trial_start
        return S.SQUEEZE

    async def squeeze(self) -> State:
        ctx = self.context
        assert ctx is not None
        latest = self.rig.pressure.pressure.latest()
        if latest is not None and latest.value >= ctx.p_init:
            return S.REGULATE             # already there: start from rest
        # The protocol's own squeeze: a constant closing speed until P_init is reached.
        squeezer = ConstantSpeedAgent(self.p.squeeze_speed_mm_s)
        squeezer.reset(ctx)
        res = await self.loop.run(
            squeezer, self.ticker, phase=PHASE_SQUEEZE, t_origin=self.trial_start, needs=self.needs,
            stop=self._trial_stop, end=lambda o: o.pressure >= ctx.p_init,
            recorder=self.recorder if self.p.record_squeeze else None,
        )
        self.steps += res.steps
        if res.stop is not None:
            self.stop_reason, self.stop_detail = res.stop, res.detail
            return S.FINISH_TRIAL
        return S.REGULATE

    async def regulate(self) -> State:
        ctx = self.context
        assert ctx is not None
        # /time counts from the first regulation step's deadline.
        self.t_origin = self.ticker.next_deadline
        await self.loop.worker.settle()
        self.agent.reset(ctx)
        res = await self.loop.run(
            self.agent, self.ticker, phase=PHASE_REGULATE, t_origin=self.t_origin, needs=self.needs,
            stop=self._trial_stop, recorder=self.recorder, sigma_from=DISCARD_S,
        )
        self.steps += res.steps
        self.stop_reason, self.stop_detail = res.stop or "timeout", res.detail
        return S.FINISH_TRIAL

    async def finish_trial(self) -> State:
        reason = self.stop_reason or "interrupted"
        await self.loop.worker.settle()
        await self.close_trial(reason, self.stop_detail, overruns=self.ticker.overruns if self.ticker else 0)
        if reason == "fault" and not self.control.stop_requested:
            await self._recover_from_fault()
        if self.control.stop_requested:
            return await self.stop_safely()
        return S.UPRIGHT

    async def upright(self) -> State:
        await self.rig.arm.move("upright")
        return S.EQUALISE

    async def equalise(self) -> State:
        await self.clock.sleep(self.p.equalise_s)
        self.p_upright = await self._mean_pressure(self.p.average_s)
        return S.RELEASE

    async def release(self) -> State:
        await self.gripper.move_to(self.w_grasp, 10.0)
        if self.run_finished():
            return S.PLACE
        return S.INVERT

    async def empty(self) -> State:
        self.status.bottles_done += 1
        self.status.message = f"bottle {self.bottle} empty after {self.trial_in_bottle} trial(s)"
        log.info(self.status.message)
        await self.rig.arm.move("upright")
        await self.gripper.move_to(self.w_grasp, 10.0)
        return S.PLACE

    async def place(self) -> State:
        await self.rig.arm.move("holder")
        await self.gripper.move_to(self.p.open_width_mm, self.cfg.safety.max_speed_mm_s)
        if self.run_finished() or self.control.stop_requested:
            return S.DONE
        return S.REFILL

    async def refill(self) -> State:
        self.status.message = f"refilling bottle {self.bottle}"
        await self.rig.assistant.refill(self.bottle)
        self.bottle += 1
        self.trial_in_bottle = 0
        return S.GRASP

    # ------------------------------------------------------------------ helpers
    async def close_trial(self, reason: str, detail: str, **attrs: Any) -> TrialResult:
        if self.recorder is not None:
            self.recorder.flush_streams()       # the scale reading that stopped the trial is part of it
            self.recorder = None
        return await super().close_trial(reason, detail, **attrs)

    def run_entry(self) -> dict[str, Any]:
        return {**super().run_entry(), "bottles": self.target_bottles, "first_bottle": self.bottle,
                **{k: v for k, v in self.agent_attrs.items() if isinstance(v, (str, int, float))}}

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

    async def _release_squeeze(self) -> None:
        try:
            await self.rig.gripper.stop()
            await self.gripper.move_to(self.w_grasp, 10.0, timeout=5.0)
        except Exception as e:  # noqa: BLE001 - report, then go on making the rig safe
            log.error("could not release the squeeze: %s", e)

    async def emergency_release(self) -> None:
        """The run was aborted at once: open to the loose grasp (bounded: 2 s), nothing more."""
        await self.rig.gripper.stop()
        await self.gripper.move_to(self.w_grasp, self.cfg.safety.max_speed_mm_s, timeout=2.0)

    async def _recover_from_fault(self) -> None:
        """Release the squeeze and wait (safely) until every needed device is healthy again.

        After ``protocol.fault_wait_s`` without recovery the run ends (as if
        Ctrl-C had been pressed), with the reason in the status message."""
        self.status.message = f"fault: {self.stop_detail}; releasing and waiting for the devices"
        log.warning(self.status.message)
        await self._release_squeeze()
        needs = self.loop.health
        if await self.clock.wait_until(lambda: self.control.stop_requested or needs(self.needs) is None,
                                       timeout=self.p.fault_wait_s, poll=0.25):
            return
        self.status.message = f"giving up after {self.p.fault_wait_s:.0f} s: {needs(self.needs)}"
        log.error(self.status.message)
        self.control.request_stop("fault")

    async def stop_safely(self) -> State:
        """A stop request: the safe state -- squeeze released, bottle upright, placed, fingers open.

        Each step is tried even when an earlier one failed (a dead arm must not
        keep the fingers closed); a second Ctrl-C cancels at once."""
        if self.control.reason in ("interrupted", "terminated", "hangup"):
            self.status.message = "stopping: releasing the squeeze, turning the bottle upright, placing it"
        await self._release_squeeze()
        for pose in ("upright", "holder"):
            try:
                await self.rig.arm.move(pose)
            except Exception as e:  # noqa: BLE001
                log.error("could not move the arm to %s: %s", pose, e)
                break
        else:
            try:
                await self.gripper.move_to(self.p.open_width_mm, self.cfg.safety.max_speed_mm_s, timeout=5.0)
            except Exception as e:  # noqa: BLE001
                log.error("could not open the gripper: %s", e)
        return S.DONE
