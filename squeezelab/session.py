"""One run from start to end: dataset, clock, rig, protocol, display, signals.

``collect``, ``eval``, ``sim calibrate`` and ``reproduce`` all run trials through
:func:`run_collection` (the robot protocol) or :func:`run_manual` (people
squeezing by hand); both go through :func:`run_protocol`:

1. SIGINT, SIGTERM and SIGHUP are taken over for the whole run (:class:`Stops`):
   from here on a signal only *asks* the run to stop, it never raises into whatever
   code runs at that moment;
2. the dataset folder is opened for this run alone (:class:`~squeezelab.dataset.Dataset`:
   locked, leftovers of a crashed run recovered and reported once).  The recovery runs
   in a worker thread and always runs to its end: a signal meanwhile is noted and acted
   on when it is done (and a recovery cut short by a SIGKILL is taken up again by the
   next start);
3. the run's randomness is derived from its seed and the index of its first
   trial (:func:`~squeezelab.dataset.run_seed`), so that appended runs never
   repeat earlier draws;
4. the rig is built on the config's clock and connected; the protocol runs
   under :func:`drive`, which turns the first stop signal into a safe stop (the
   trial's file finished and kept, the rig brought to its safe state) and a second
   SIGINT or SIGTERM into an immediate cancel.  A closed terminal or standard output
   (:class:`~squeezelab.display.ConsoleStream`) stops the run as Ctrl-C does;
5. the rig is closed and the lock released, whatever happened.

A stop asked for before the first trial (during the recovery, while the rig
connects) collects nothing and loses nothing: the run ends there, the rig (if
it was started) is closed at rest, and the command exits 0 like any other
requested stop.  A signal before the run takes the signals over (while the
command loads its config) is Python's KeyboardInterrupt: exit 130.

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
from squeezelab.display import OUTPUT_CLOSED, open_console, stream_of
from squeezelab.loop import RunControl
from squeezelab.protocols.base import RunStatus, TrialResult
from squeezelab.rig import build_rig, rig_kinds

#: Signals that ask for a safe stop, and the reason they give.
STOP_SIGNALS = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated", signal.SIGHUP: "hangup"}
#: Stop reasons that a person or the system asked for (the run stops safely; nothing is lost).
REQUESTED_STOPS = (*STOP_SIGNALS.values(), OUTPUT_CLOSED)


@dataclass
class RunOutcome:
    status: RunStatus
    interrupted: bool                 # a person or a signal asked the run to stop
    sim_seconds: float
    overruns: int
    stop_reason: str = ""             # why the run stopped early ("" when it ran to its end)
    recovered: list[Recovery] = field(default_factory=list)
    trace: list[Any] = field(default_factory=list)
    rig_started: bool = True          # False: stopped before the rig was started (nothing moved)
    aborted: bool = False             # a second SIGINT/SIGTERM cancelled at once: only the squeeze was released

    @property
    def lost(self) -> list[str]:
        return self.status.lost

    @property
    def ok(self) -> bool:
        """Nothing was lost (a requested stop is fine: its trial is kept as interrupted)."""
        return not self.status.lost and self.stop_reason not in ("fault", "write error")


class Stops:
    """The run's stop requests: signals, and a standard output that closed.

    The first request asks ``control`` for a safe stop; a second SIGINT or SIGTERM
    calls :attr:`abort` (cancel at once).  SIGHUP never aborts: a terminal that closes
    sends it more than once (the kernel to the foreground group, the shell to its
    jobs), and nobody is there to have asked twice.  A closed stdout asks for the safe
    stop only (it is no press).  The handlers run in the event loop, never inside
    whatever code the signal interrupted."""

    def __init__(self, control: RunControl, console: Console | None = None) -> None:
        self.control = control
        self.console = console
        self.presses = 0
        self.abort: Callable[[], Any] | None = None
        self.aborted = False
        #: Whether a trial's file is open now (set by :func:`drive`; None: the run has not started).
        self.in_trial: Callable[[], bool] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._installed: dict[int, Any] = {}
        self._stream = stream_of(console)

    def install(self) -> "Stops":
        self._loop = loop = asyncio.get_running_loop()
        for sig, reason in STOP_SIGNALS.items():
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                before = signal.getsignal(sig)
                if sig == signal.SIGHUP and before is signal.SIG_IGN:
                    continue                    # nohup: the user asked for the run to outlive the terminal
                loop.add_signal_handler(sig, self.on_signal, reason)
                self._installed[sig] = before
        if self._stream is not None:
            self._stream.add_listener(self._output_closed)
            self._stream.watch()
        return self

    def uninstall(self) -> None:
        if self._stream is not None:
            self._stream.unwatch()
            self._stream.remove_listener(self._output_closed)
        loop = self._loop
        for sig, before in self._installed.items():
            if loop is not None:
                with contextlib.suppress(Exception):
                    loop.remove_signal_handler(sig)
            with contextlib.suppress(TypeError, ValueError):
                signal.signal(sig, before)      # e.g. the CLI's own SIGTERM -> KeyboardInterrupt
        self._installed.clear()

    def on_signal(self, reason: str) -> None:
        if self.presses and reason == "hangup":
            return
        self.presses += 1
        if self.presses == 1:
            self.control.request_stop(reason)
            if self.in_trial is None:
                what = "stopping once the start-up is done (no trial has started)"
            elif self.in_trial():
                what = "finishing this trial's file and stopping safely"
            else:
                what = "stopping safely (no trial is in progress)"
            again = " (again to abort at once)" if reason != "hangup" and self.in_trial is not None else ""
            self._say(f"{reason}: {what}{again}")
        elif self.abort is not None:
            self.aborted = True
            self.abort()

    def _output_closed(self, why: str) -> None:
        """From the stream (any thread): stop as Ctrl-C does, in the event loop."""
        def stop() -> None:
            if not self.control.stop_requested:
                self.control.request_stop(OUTPUT_CLOSED)

        loop = self._loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(stop)

    def _say(self, text: str) -> None:
        if self.console is not None:
            with contextlib.suppress(Exception):      # a closed terminal (SIGHUP) must not stop the stop
                self.console.print(f"[yellow]{text.strip()}[/]")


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
    reported: bool = False,
    **build: Any,
) -> RunOutcome:
    """Open the dataset, build and start the rig, run ``make_protocol(rig, dataset, control, seed)``.

    ``reported``: the caller prints the outcome's ``lost`` lines itself
    (:func:`~squeezelab.display.report_outcome`), so the protocol does not log them too."""
    seed = cfg.seed if seed is None else seed
    control = RunControl()
    stops = Stops(control, console).install()
    try:
        # In a thread: the event loop stays free to take a signal while leftovers are
        # recovered, and the recovery itself is never interrupted by one.
        dataset = await asyncio.to_thread(Dataset.open, out, describe_command())
        try:
            if console is not None:
                con = open_console(console)
                for r in dataset.recovered:
                    con.print(f"[yellow]{r.line()}[/]", highlight=False)
            if control.stop_requested:
                return _before_first_trial(control, dataset, rig_started=False)
            rseed = run_seed(seed, dataset.next_index)
            starting = asyncio.ensure_future(start_rig(cfg, rseed, setup, control=control, **build))
            stops.abort = starting.cancel
            try:
                rig, control = await starting
            except asyncio.CancelledError:
                if not control.stop_requested:
                    raise
                return _before_first_trial(control, dataset, rig_started=False)
            finally:
                stops.abort = None
            if control.stop_requested:
                await rig.close()                  # connected, nothing moved: at rest
                return _before_first_trial(control, dataset, rig_started=True)
            try:
                protocol = make_protocol(rig, dataset, control, rseed)
                if reported and hasattr(protocol, "log_lost"):
                    protocol.log_lost = False
            except BaseException:
                await rig.close()
                raise
            clock = rig.clock
            t_start = clock.now()
            status = await drive(protocol, rig, control, console=console, live=live, name=name, stops=stops)
            return RunOutcome(status=status, interrupted=control.reason in REQUESTED_STOPS,
                              sim_seconds=clock.now() - t_start, overruns=clock.overruns,
                              stop_reason=control.reason if control.stop_requested else "",
                              recovered=list(dataset.recovered), trace=list(status.history),
                              aborted=stops.aborted)
        finally:
            dataset.close()
    finally:
        stops.uninstall()


def _before_first_trial(control: RunControl, dataset: Dataset, rig_started: bool) -> RunOutcome:
    """A stop asked for before the protocol started: nothing collected, nothing lost."""
    return RunOutcome(status=RunStatus(message=f"{control.reason} before the first trial"),
                      interrupted=control.reason in REQUESTED_STOPS, sim_seconds=0.0, overruns=0,
                      stop_reason=control.reason, recovered=list(dataset.recovered), rig_started=rig_started)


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
    reported: bool = False,
) -> RunOutcome:
    """Run the collection protocol with ``agent``.  ``setup(rig)`` may plug extra
    behaviour into the rig before it starts (a test's fault injection); ``reported``:
    see :func:`run_protocol`."""
    from squeezelab.protocols.collect import CollectProtocol

    def make(rig: Any, dataset: Dataset, control: RunControl, rseed: int) -> CollectProtocol:
        return CollectProtocol(cfg, rig, agent, dataset, trials=trials, bottles=bottles, control=control,
                               seed=rseed, agent_attrs=agent_attrs, on_trial=on_trial, observer=observer)

    # The rig builds the trigger when the agent reads it (teleoperation).
    trigger = needs_trigger or "trigger" in getattr(agent, "needs", ())
    return await run_protocol(cfg, out, make, seed=seed, console=console, live=live, setup=setup,
                              reported=reported, trigger=trigger)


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
    reported: bool = False,
) -> RunOutcome:
    """Run the manual protocol on a rig of the pressure sensor and the hand that squeezes it."""
    from squeezelab.agents.registry import make_agent
    from squeezelab.protocols.manual import MANUAL_KINDS, ManualProtocol

    def make(rig: Any, dataset: Dataset, control: RunControl, rseed: int) -> ManualProtocol:
        return ManualProtocol(cfg, rig, make_agent("manual", cfg), dataset, people=people, trials=trials,
                              control=control, seed=rseed, on_trial=on_trial, observer=observer)

    return await run_protocol(cfg, out, make, seed=seed, console=console, live=live, setup=setup,
                              name="manual-protocol", reported=reported, kinds=MANUAL_KINDS)


async def start_rig(cfg: Config, seed: int, setup: Callable[[Any], None] | None = None, *,
                    control: RunControl | None = None, **build: Any) -> tuple[Any, RunControl]:
    """Build the rig on the config's clock, connect it, let ``setup(rig)`` plug in
    what it needs, start its tasks.  A rig that fails to start (or whose start is
    cancelled) is closed before the error goes on: no device is left connected."""
    # Real time when a device to be built is real or a person is in the loop (rig.clock decides otherwise).
    clock = make_clock(cfg.rig.realtime_for(rig_kinds(cfg, **build)), cfg.rig.rt_priority)
    rig = build_rig(cfg, clock, seed, **build)
    try:
        await rig.connect()
        if setup is not None:
            setup(rig)
        rig.start()
    except BaseException:
        with contextlib.suppress(Exception):
            await asyncio.shield(rig.close())
        raise
    return rig, control if control is not None else RunControl()


async def drive(protocol: Any, rig: Any, control: RunControl, *, console: Console | None = None,
                live: bool = True, name: str = "protocol", stops: Stops | None = None) -> Any:
    """Run a protocol (anything with ``run()`` and ``status``) to its end on a started rig.

    Shows the live display; the first SIGINT (Ctrl-C), SIGTERM or SIGHUP, or a closed
    standard output, becomes ``control.request_stop`` (the protocol finishes the trial's
    file and brings the rig to its safe state), a second SIGINT or SIGTERM an immediate
    cancel (:class:`Stops`; ``stops`` when the caller took the signals over already).
    Always stops the display and closes the rig -- each step even when the one before
    it failed.  Returns the protocol's status.
    """
    clock = rig.clock
    task: asyncio.Task | None = None

    def abort() -> None:
        if task is not None:
            task.cancel()

    own = stops is None
    if stops is None:
        stops = Stops(control, console).install()
    stops.abort = abort
    stops.in_trial = lambda: getattr(protocol, "writer", None) is not None
    display = None
    try:
        if live and console is not None:
            from squeezelab.display import LiveDisplay

            display = LiveDisplay(protocol, console)
            with contextlib.suppress(OSError, ValueError):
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
        stops.abort = None
        stops.in_trial = lambda: False
        try:
            if display is not None:
                display.stop()
        finally:
            try:
                if own:
                    stops.uninstall()
            finally:
                try:
                    loop_ = getattr(protocol, "loop", None)
                    if loop_ is not None and hasattr(loop_, "worker"):
                        loop_.worker.close()
                finally:
                    await rig.close()
