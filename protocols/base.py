"""What every trial protocol shares: the state-machine driver, trial files, the summary.

A protocol is a class with an ``enum`` of states, a transition table
(:attr:`TrialProtocol.TRANSITIONS`: state -> the states it may hand over to) and
one method per state, named after it (``State.GRASP`` -> ``grasp()``), that does
its work and returns the next state.  :meth:`TrialProtocol.run` drives it from
``START`` to ``DONE`` and refuses a hand-over the table does not list, so the
table *is* the protocol's flow (each protocol's docstring prints it, and a test
checks the two agree).

Three rules hold for every protocol, whatever its states:

* **A stop request** (Ctrl-C, SIGTERM, SIGHUP: :class:`~squeezelab.loop.RunControl`)
  is acted on when a state is entered, except in the states that finish the
  trial in progress (``FINISHING``): the trial's file is kept as
  ``interrupted`` and :meth:`stop_safely` brings the rig to its safe state.
* **Nothing is reported that was not written.**  A trial whose file could not
  be written (disk full, I/O error, permission) is *lost*: it is said in one
  line, counted in :attr:`lost`, never listed complete, and the run stops
  safely (the exit code is then non-zero).  Earlier files and the manifest stay
  as they were.  A manifest that cannot be updated is reported the same way
  (the trial file itself is kept).
* **Trial files go through one dataset** (:class:`~squeezelab.dataset.Dataset`):
  locked for the run, numbered without gaps, never overwritten.
"""

from __future__ import annotations

import asyncio
import enum
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping

from squeezelab.agents.base import Agent
from squeezelab.config import Config
from squeezelab.dataset import Dataset, DatasetWriteError
from squeezelab.episodes import EpisodeWriteError, EpisodeWriter, episode_name, read_episode
from squeezelab.loop import LiveStats, RunControl
from squeezelab.metrics import scale_fit, sigma
from squeezelab.rig import Rig

log = logging.getLogger(__name__)


class ProtocolError(RuntimeError):
    """A state handed over to a state the transition table does not allow (a bug)."""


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
    lost: bool = False          # the file could not be written: nothing of this trial is on disk


@dataclass
class RunStatus:
    """Shared with the live display (read-only there)."""

    state: enum.Enum | None = None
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
    history: list[enum.Enum] = field(default_factory=list)    # every state entered, in order
    lost: list[str] = field(default_factory=list)             # one line per thing that could not be written


class TrialProtocol:
    """Base of the protocols: the driver, the trial file's life, the summary.

    Subclasses set ``State``, ``START``, ``DONE``, ``TRANSITIONS``, ``FINISHING``,
    ``COMPLETE_REASONS`` and write one method per state (plus :meth:`stop_safely`)."""

    State: ClassVar[type[enum.Enum]]
    START: ClassVar[enum.Enum]
    DONE: ClassVar[enum.Enum]
    #: state -> the states its method may return
    TRANSITIONS: ClassVar[Mapping[enum.Enum, tuple[enum.Enum, ...]]]
    #: states that run even when a stop was requested (they finish the trial in progress)
    FINISHING: ClassVar[frozenset] = frozenset()
    #: stop reasons that make a trial complete
    COMPLETE_REASONS: ClassVar[tuple[str, ...]] = ()
    #: Log each thing lost at ERROR.  False when the caller prints the run's outcome itself
    #: (``collect``: :func:`squeezelab.display.report_outcome` says each ``lost:`` line), so
    #: that a full disk is one line, not the same line twice (it is then logged at INFO).
    log_lost: bool = True

    def __init__(self, cfg: Config, rig: Rig, agent: Agent, dataset: Dataset, *, control: RunControl,
                 seed: int, target_trials: int | None, target_bottles: int | None,
                 on_trial: Callable[[TrialResult], None] | None = None, observer: Any = None) -> None:
        self.cfg = cfg
        self.p = cfg.protocol
        self.rig = rig
        self.clock = rig.clock
        self.agent = agent
        self.dataset = dataset
        self.out = dataset.folder
        self.control = control
        self.seed = seed
        self.on_trial = on_trial
        self.observer = observer
        self.target_trials = target_trials
        self.target_bottles = target_bottles
        self.status = RunStatus(target_trials=target_trials, target_bottles=target_bottles)
        self.live = LiveStats()
        self.writer: EpisodeWriter | None = None
        self.trial_index = -1
        self.t_origin = math.nan
        self.stop_reason: str | None = None
        self.stop_detail = ""

    # ------------------------------------------------------------------ the driver
    async def run(self) -> RunStatus:
        try:
            self.dataset.add_run(self.run_entry())
        except DatasetWriteError as e:
            self._lose(str(e))
            return self.status
        state = self.START
        try:
            while state is not self.DONE:
                self._enter(state)
                if self.control.stop_requested and state not in self.FINISHING:
                    state = self._checked(state, await self.stop_safely(), stopping=True)
                    continue
                state = self._checked(state, await self.handler(state)())
            self._enter(self.DONE)
        finally:
            # Whatever happened, a trial file in progress is finished and kept.
            if self.writer is not None:
                await self.close_trial(self.stop_reason or "interrupted", self.stop_detail or "run aborted")
        return self.status

    def handler(self, state: enum.Enum) -> Callable[[], Any]:
        return getattr(self, state.name.lower())

    def _enter(self, state: enum.Enum) -> None:
        self.status.state = state
        self.status.history.append(state)

    def _checked(self, came_from: enum.Enum, nxt: enum.Enum, stopping: bool = False) -> enum.Enum:
        allowed = self.STOP_TARGETS if stopping else self.TRANSITIONS.get(came_from, ())
        if nxt not in allowed:
            raise ProtocolError(f"{type(self).__name__}: {came_from.name} handed over to {nxt.name}, "
                                f"which the transition table does not allow (allowed: "
                                f"{', '.join(s.name for s in allowed) or 'none'})")
        return nxt

    #: where :meth:`stop_safely` may lead
    STOP_TARGETS: ClassVar[tuple[enum.Enum, ...]] = ()

    async def stop_safely(self) -> enum.Enum:
        """Bring the rig to its safe state after a stop request; return the next state."""
        raise NotImplementedError

    # ------------------------------------------------------------------ what a subclass describes
    def run_entry(self) -> dict[str, Any]:
        """The manifest's record of this run."""
        return {"agent": self.agent.name, "seed": self.seed, "trials": self.target_trials,
                "sim": self.rig.sim, "first_trial": self.dataset.next_index}

    def trial_attrs(self) -> dict[str, Any]:
        """Attributes every trial file of this run carries (a subclass adds its own)."""
        return {"sim": self.rig.sim, "agent": self.agent.name, "seed": self.seed, "config": self.cfg.to_json()}

    def run_finished(self) -> bool:
        st = self.status
        if self.target_trials is not None and st.trials_done >= self.target_trials:
            return True
        if self.target_bottles is not None and st.bottles_done >= self.target_bottles:
            return True
        return False

    # ------------------------------------------------------------------ trial files
    def open_trial(self, attrs: dict[str, Any], **writer: Any) -> EpisodeWriter:
        """Start the file of trial ``self.trial_index`` (allocated by :meth:`next_trial`)."""
        from squeezelab.clock import utc_timestamp

        full = {**self.trial_attrs(), "trial": self.trial_index, "started_at": utc_timestamp(), **attrs}
        self.writer = EpisodeWriter(self.out / episode_name(self.trial_index), full,
                                    compression=self.cfg.episodes.image_compression,
                                    flush_every=self.cfg.episodes.flush_every,
                                    flush_s=self.cfg.episodes.flush_s, **writer)
        self.stop_reason, self.stop_detail = None, ""
        self.live = LiveStats()
        if self.observer is not None:
            self.observer.trial_started(full)
        return self.writer

    def next_trial(self) -> int:
        self.trial_index = self.dataset.allocate()
        return self.trial_index

    async def close_trial(self, reason: str, detail: str, **attrs: Any) -> TrialResult:
        """Finish the trial's file, list it, summarise it.  A file that could not be
        written makes the trial lost and asks the run to stop (safely)."""
        writer, self.writer = self.writer, None
        assert writer is not None
        complete = reason in self.COMPLETE_REASONS
        path: Path | None = None
        problem = ""
        writer.finish(reason, complete, t_origin=self.t_origin, fault=detail, **attrs)
        try:
            path = await asyncio.to_thread(writer.wait)
        except EpisodeWriteError as e:
            problem = str(e)
        result = self.summarise(path, reason, complete and path is not None, detail)
        if path is None:
            result.lost = True
            self._lose(f"trial {self.trial_index} lost: {problem}")
        else:
            try:
                self.dataset.add_trial(path, self._entry_attrs(result), result.steps, result.sigma_pa,
                                       **self.manifest_extra())
            except DatasetWriteError as e:
                self._lose(f"{e}; {path.name} itself is kept")
        self.status.results.append(result)
        self.status.trials_done += 1
        if self.observer is not None:
            self.observer.trial_finished(result)
        if self.on_trial is not None:
            self.on_trial(result)
        return result

    def _entry_attrs(self, r: TrialResult) -> dict[str, Any]:
        return {"trial": r.trial, "bottle": r.bottle, "trial_in_bottle": r.trial_in_bottle,
                "agent": self.agent.name, "complete": r.complete, "stop_reason": r.stop_reason,
                "duration_s": r.duration_s if math.isfinite(r.duration_s) else 0.0}

    def manifest_extra(self) -> dict[str, Any]:
        """Extra fields of this run's manifest entries (a subclass adds e.g. the person)."""
        return {}

    def _lose(self, line: str) -> None:
        log.log(logging.ERROR if self.log_lost else logging.INFO, "%s", line)
        self.status.lost.append(line)
        self.status.message = line
        if not self.control.stop_requested:
            self.control.request_stop("write error")

    def summarise(self, path: Path | None, reason: str, complete: bool, detail: str) -> TrialResult:
        sig = flow = rmse = dur = math.nan
        steps = 0
        if path is not None:
            try:
                ep = read_episode(path, gripper=False)
                sig = sigma(ep.time, ep.pressure)
                if len(ep.scale_time):
                    fit = scale_fit(ep.scale_time, ep.scale_weight)
                    flow, rmse = fit.slope, fit.rmse
                dur = float(ep.time[-1]) if len(ep.time) else 0.0
                steps = len(ep.time)
            except Exception as e:  # noqa: BLE001 - the file is there; only its summary failed
                log.error("%s: written, but it does not read back: %s", path, e)
                detail = (detail + "; " if detail else "") + "does not read back"
                complete = False
        st = self.status
        return TrialResult(
            trial=self.trial_index, bottle=st.bottle, trial_in_bottle=st.trial_in_bottle, file=path,
            stop_reason=reason, complete=complete, duration_s=dur, sigma_pa=sig, flow_g_s=flow, rmse_g=rmse,
            p_rest=st.p_rest, p_init=st.p_init, steps=steps, detail=detail,
        )


def transition_table(protocol: type[TrialProtocol]) -> str:
    """The transition table as text, one ``STATE -> NEXT | NEXT`` line per state (for docstrings and tests)."""
    width = max(len(s.name) for s in protocol.TRANSITIONS)
    return "\n".join(f"{s.name:<{width}} -> {' | '.join(n.name for n in nxt)}"
                     for s, nxt in protocol.TRANSITIONS.items())
