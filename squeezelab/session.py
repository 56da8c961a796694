"""One collection run from start to end: clock, rig, protocol, display, Ctrl-C.

``collect``, ``eval``, ``sim calibrate`` and ``reproduce`` all run trials through
:func:`run_collection`.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from rich.console import Console

from squeezelab.agents.base import Agent
from squeezelab.clock import make_clock
from squeezelab.config import Config
from squeezelab.loop import RunControl
from squeezelab.rig import build_rig
from squeezelab.protocols.collect import CollectProtocol, RunStatus, TrialResult


@dataclass
class RunOutcome:
    status: RunStatus
    interrupted: bool
    sim_seconds: float
    overruns: int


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
    p_init_mode: str | None = None,
    on_trial: Callable[[TrialResult], None] | None = None,
    needs_trigger: bool = False,
    setup: Callable[[Any], None] | None = None,
) -> RunOutcome:
    """Run the collection protocol with ``agent``.  ``setup(rig)`` may plug extra
    behaviour into the rig before it starts (e.g. a simulated operator)."""
    seed = cfg.seed if seed is None else seed
    rig, control = await start_rig(cfg, seed, setup, trigger=needs_trigger)
    clock = rig.clock
    protocol = CollectProtocol(cfg, rig, agent, out, trials=trials, bottles=bottles, control=control,
                               seed=seed, agent_attrs=agent_attrs, p_init_mode=p_init_mode, on_trial=on_trial)
    t_start = clock.now()
    status = await drive(protocol, rig, control, console=console, live=live)
    return RunOutcome(status=status, interrupted=control.stop_requested, sim_seconds=clock.now() - t_start,
                      overruns=clock.overruns)


async def start_rig(cfg: Config, seed: int, setup: Callable[[Any], None] | None = None,
                    **build: Any) -> tuple[Any, RunControl]:
    """Build the rig on the config's clock, connect it, let ``setup(rig)`` plug in
    what it needs (a simulated operator or hand), start its tasks."""
    clock = make_clock(cfg.rig.realtime, cfg.rig.rt_priority)
    rig = build_rig(cfg, clock, seed, **build)
    await rig.connect()
    if setup is not None:
        setup(rig)
    rig.start()
    return rig, RunControl()


async def drive(protocol: Any, rig: Any, control: RunControl, *, console: Console | None = None,
                live: bool = True, name: str = "protocol") -> Any:
    """Run a protocol (anything with ``run()`` and ``status``) to its end on a started rig.

    Shows the live display, turns the first Ctrl-C into ``control.request_stop``
    (the protocol finishes the trial's file and releases the squeeze) and the
    second into an immediate cancel; always closes the rig.  Returns the
    protocol's status.
    """
    clock = rig.clock
    loop = asyncio.get_running_loop()
    presses = 0
    task: asyncio.Task | None = None

    def on_sigint() -> None:
        nonlocal presses
        presses += 1
        if presses == 1:
            control.request_stop("interrupted")
            if console is not None:
                console.print("[yellow]Ctrl-C: finishing this trial's file and stopping safely "
                              "(press again to abort at once)[/]")
        elif task is not None:
            task.cancel()

    installed = False
    with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
        loop.add_signal_handler(signal.SIGINT, on_sigint)
        installed = True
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
            return protocol.status
    finally:
        if display is not None:
            display.stop()
        if installed:
            loop.remove_signal_handler(signal.SIGINT)
        await rig.close()
