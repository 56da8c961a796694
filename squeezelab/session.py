"""One run from start to end: dataset, clock, rig, protocol, display, signals.

``collect``, ``eval``, ``sim calibrate`` and ``reproduce`` all run trials through
:func:`run_collection` (the robot protocol) or :func:`run_manual` (people
squeezing by hand); both go through :func:`run_protocol`:

1. the dataset folder is opened for this run alone (:class:`~squeezelab.dataset.Dataset`:
   locked, leftovers of a crashed run recovered and reported);
2. the run's randomness is derived from its seed and the index of its first
   trial (:func:`~squeezelab.dataset.run_seed`), so that appended runs never
   repeat earlier draws;
3. the rig is built on the config's clock and connected; the protocol runs
   under :func:`drive`, which turns SIGINT, SIGTERM and SIGHUP into a safe stop;
4. the rig is closed and the lock released, whatever happened.

:attr:`RunOutcome.ok` is False when anything was lost; the commands then exit 1.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from rich.console import Console

from squeezelab.agents.base import Agent
from squeezelab.clock import make_clock
from squeezelab.config import Config
from squeezelab.dataset import Dataset, Recovery, describe_command, run_seed
from squeezelab.loop import RunControl
from squeezelab.protocols.base import RunStatus, TrialResult
from squeezelab.rig import build_rig, rig_kinds

#: Signals that ask for a safe stop, and the reason they give.
STOP_SIGNALS = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated", signal.SIGHUP: "hangup"}


@dataclass
class RunOutcome:
    status: RunStatus
    interrupted: bool                 # a person or a signal asked the run to stop
    sim_seconds: float
    overruns: int
    stop_reason: str = ""             # why the run stopped early ("" when it ran to its end)
    recovered: list[Recovery] = field(default_factory=list)
    trace: list[Any] = field(default_factory=list)

    @property
    def lost(self) -> list[str]:
        return self.status.lost

    @property
    def ok(self) -> bool:
        """Nothing was lost (a requested stop is fine: its trial is kept as interrupted)."""
        return not self.status.lost and self.stop_reason not in ("fault", "write error")


async def run_protocol(
    cfg: Config,
    out: Path,
    make_protocol: Callable[[Any, Dataset, RunControl, int], Any],
    *,
    seed: int | None = None,
    console: Console | None = None,
    live: bool = True,
    setup: Callable[[Any], None] | None = None,
    name: str = "protocol",
    **build: Any,
) -> RunOutcome:
    """Open the dataset, build and start the rig, run ``make_protocol(rig, dataset, control, seed)``."""
    seed = cfg.seed if seed is None else seed
    dataset = Dataset.open(out, describe_command())
    try:
        if console is not None:
            for r in dataset.recovered:
                console.print(f"[yellow]{r.line()}[/]", highlight=False)
        rseed = run_seed(seed, dataset.next_index)
        rig, control = await start_rig(cfg, rseed, setup, **build)
        protocol = make_protocol(rig, dataset, control, rseed)
        clock = rig.clock
        t_start = clock.now()
        status = await drive(protocol, rig, control, console=console, live=live, name=name)
        return RunOutcome(status=status, interrupted=control.reason in STOP_SIGNALS.values(),
                          sim_seconds=clock.now() - t_start, overruns=clock.overruns,
                          stop_reason=control.reason if control.stop_requested else "",
                          recovered=list(dataset.recovered), trace=list(status.history))
    finally:
        dataset.close()


async def run_collection(
    cfg: Config,
    agent: Agent,
    out: Path,
    *,
    trials: int | None,
    bottles: int | None,
    seed: int | None = None,
    console: Console | None = None,
    live: bool = True,
    agent_attrs: dict[str, Any] | None = None,
    on_trial: Callable[[TrialResult], None] | None = None,
    needs_trigger: bool = False,
    setup: Callable[[Any], None] | None = None,
    observer: Any = None,
) -> RunOutcome:
    """Run the collection protocol with ``agent``.  ``setup(rig)`` may plug extra
    behaviour into the rig before it starts (a test's fault injection)."""
    from squeezelab.protocols.collect import CollectProtocol

    def make(rig: Any, dataset: Dataset, control: RunControl, rseed: int) -> CollectProtocol:
        return CollectProtocol(cfg, rig, agent, dataset, trials=trials, bottles=bottles, control=control,
                               seed=rseed, agent_attrs=agent_attrs, on_trial=on_trial, observer=observer)

    # The rig builds the trigger when the agent reads it (teleoperation).
    trigger = needs_trigger or "trigger" in getattr(agent, "needs", ())
    return await run_protocol(cfg, out, make, seed=seed, console=console, live=live, setup=setup,
                              trigger=trigger)


async def run_manual(
    cfg: Config,
    out: Path,
    *,
    people: int,
    trials: int | None = None,
    seed: int | None = None,
    console: Any = None,
    live: bool = True,
    setup: Callable[[Any], None] | None = None,
    on_trial: Callable[[TrialResult], None] | None = None,
    observer: Any = None,
) -> RunOutcome:
    """Run the manual protocol on a rig of the pressure sensor and the hand that squeezes it."""
    from squeezelab.agents.registry import make_agent
    from squeezelab.protocols.manual import MANUAL_KINDS, ManualProtocol

    def make(rig: Any, dataset: Dataset, control: RunControl, rseed: int) -> ManualProtocol:
        return ManualProtocol(cfg, rig, make_agent("manual", cfg), dataset, people=people, trials=trials,
                              control=control, seed=rseed, on_trial=on_trial, observer=observer)

    return await run_protocol(cfg, out, make, seed=seed, console=console, live=live, setup=setup,
                              name="manual-protocol", kinds=MANUAL_KINDS)


async def start_rig(cfg: Config, seed: int, setup: Callable[[Any], None] | None = None,
                    **build: Any) -> tuple[Any, RunControl]:
    """Build the rig on the config's clock, connect it, let ``setup(rig)`` plug in
    what it needs, start its tasks."""
    # Real time when a device to be built is real or a person is in the loop (rig.clock decides otherwise).
    clock = make_clock(cfg.rig.realtime_for(rig_kinds(cfg, **build)), cfg.rig.rt_priority)
    rig = build_rig(cfg, clock, seed, **build)
    await rig.connect()
    if setup is not None:
        setup(rig)
    rig.start()
    return rig, RunControl()


async def drive(protocol: Any, rig: Any, control: RunControl, *, console: Console | None = None,
                live: bool = True, name: str = "protocol") -> Any:
    """Run a protocol (anything with ``run()`` and ``status``) to its end on a started rig.

    Shows the live display, turns the first SIGINT (Ctrl-C), SIGTERM or SIGHUP
    into ``control.request_stop`` (the protocol finishes the trial's file and
    brings the rig to its safe state) and a second one into an immediate
    cancel; always closes the rig.  Returns the protocol's status.
    """
    clock = rig.clock
    loop = asyncio.get_running_loop()
    presses = 0
    task: asyncio.Task | None = None

    def on_signal(reason: str) -> None:
        nonlocal presses
        presses += 1
        if presses == 1:
            control.request_stop(reason)
            if console is not None:
                with contextlib.suppress(Exception):      # a closed terminal (SIGHUP) must not stop the stop
                    console.print(f"[yellow]{reason}: finishing this trial's file and stopping safely "
                                  "(again to abort at once)[/]")
        elif task is not None:
            task.cancel()

    installed: dict[int, Any] = {}
    for sig, reason in STOP_SIGNALS.items():
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            before = signal.getsignal(sig)
            loop.add_signal_handler(sig, on_signal, reason)
            installed[sig] = before
    display = None
    try:
        if live and console is not None:
            from squeezelab.display import LiveDisplay

            display = LiveDisplay(protocol, console)
            display.start()
        task = clock.spawn(protocol.run(), name=name)
        try:
            return await task
        except asyncio.CancelledError:
            # Aborted at once (a second Ctrl-C): still release the squeeze, with one bounded command.
            release = getattr(protocol, "emergency_release", None)
            if release is not None:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(release(), 3.0)
            return protocol.status
    finally:
        if display is not None:
            display.stop()
        for sig, before in installed.items():
            loop.remove_signal_handler(sig)
            with contextlib.suppress(TypeError, ValueError):
                signal.signal(sig, before)      # e.g. the CLI's own SIGTERM -> KeyboardInterrupt
        loop_ = getattr(protocol, "loop", None)
        if loop_ is not None and hasattr(loop_, "worker"):
            loop_.worker.close()
        await rig.close()
