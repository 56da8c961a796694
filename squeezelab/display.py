"""The rich live display of a collection run, the summary table at its end, and the
standard streams the command line writes to.

The display only reads the protocol's :class:`RunStatus` and the loop's live
statistics; it refreshes on its own (wall-clock) timer and never slows the run.

The command line's consoles write through :class:`ConsoleStream`: a terminal that
closes (the pty goes away: ``EIO``) or a pipe whose reader is gone (``| head``:
``EPIPE``) never turns a write into a traceback.  The stream says it closed, the
run stops as on Ctrl-C (:mod:`squeezelab.session` listens), and what is still to
be said goes to the other stream if that one is still open (:func:`open_console`).
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import select
import stat
import sys
import threading
from typing import Any, Callable, Iterable

from rich.console import Console, Group
from rich.live import Live
from rich.markup import escape
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from squeezelab.outputs import redirect_to_devnull

#: The stop reason of a run whose standard output closed (a terminal or a pipe): like Ctrl-C.
OUTPUT_CLOSED = "stdout closed"


class ConsoleStream:
    """``sys.stdout`` or ``sys.stderr`` as a console writes it, which a closed terminal or pipe cannot break.

    The stream is looked up at each write (pytest's capture, rich's own redirection
    during a live display), so it is always the one Python has now.  The first write
    or flush that fails with an ``OSError`` (``EIO``: the terminal is gone; ``EPIPE``:
    the reader of the pipe is gone) or on a closed file marks it closed: its file
    descriptor is pointed at ``/dev/null`` -- so that Python's own flush at exit does not
    print "Exception ignored ... BrokenPipeError" -- each listener is told once, and
    later writes are dropped.  :meth:`watch` notices the same without a write (a run
    with ``--quiet`` says nothing until its summary)."""

    def __init__(self, name: str) -> None:
        self.name = name                      # "stdout" | "stderr"
        self.closed_by = ""                   # why it closed ("" while it is open)
        self._listeners: list[Callable[[str], None]] = []
        self._lock = threading.Lock()
        self._watch_stop: threading.Event | None = None

    # ------------------------------------------------------------------ the stream
    @property
    def stream(self) -> Any:
        s = getattr(sys, self.name, None)
        s = getattr(s, "rich_proxied_file", s)     # rich's FileProxy while a live display runs
        if s is None or s is self:
            s = getattr(sys, f"__{self.name}__", None)
        return s

    @property
    def closed(self) -> bool:
        return bool(self.closed_by)

    def write(self, text: str) -> int:
        if self.closed_by:
            return len(text)
        s = self.stream
        if s is None:
            return len(text)
        try:
            return s.write(text)
        except (OSError, ValueError) as e:        # ValueError: "I/O operation on closed file"
            self.lost(e)
            return len(text)

    def flush(self) -> None:
        if self.closed_by:
            return
        s = self.stream
        if s is None:
            return
        try:
            s.flush()
        except (OSError, ValueError) as e:
            self.lost(e)

    def isatty(self) -> bool:
        if self.closed_by:
            return False
        try:
            return bool(self.stream.isatty())
        except (AttributeError, OSError, ValueError):
            return False

    def fileno(self) -> int:
        return self.stream.fileno()

    def __getattr__(self, name: str) -> Any:
        if name.startswith("rich_") or name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.stream, name)

    # ------------------------------------------------------------------ closing
    def lost(self, e: BaseException | str) -> None:
        """The stream is gone: mute it (its descriptor to /dev/null) and tell the listeners, once."""
        with self._lock:
            if self.closed_by:
                return
            self.closed_by = e if isinstance(e, str) else _why(e)
            listeners = list(self._listeners)
        self._mute()
        for fn in listeners:
            with contextlib.suppress(Exception):
                fn(self.closed_by)

    def _mute(self) -> None:
        try:
            fd = self.stream.fileno()
        except (AttributeError, OSError, ValueError):
            return                                 # not a descriptor (pytest's capture): nothing flushes it at exit
        redirect_to_devnull(fd)

    def add_listener(self, fn: Callable[[str], None]) -> None:
        """Call ``fn(why)`` when the stream closes (at once if it already has); from any thread."""
        with self._lock:
            self._listeners.append(fn)
            why = self.closed_by
        if why:
            with contextlib.suppress(Exception):
                fn(why)

    def remove_listener(self, fn: Callable[[str], None]) -> None:
        with self._lock, contextlib.suppress(ValueError):
            self._listeners.remove(fn)

    def watch(self, every_s: float = 0.5) -> None:
        """Notice a closed terminal or pipe without writing to it: a thread polls the descriptor
        for ``POLLERR`` / ``POLLHUP`` (a pipe without a reader, a hung-up terminal).  Only
        terminals, pipes and sockets are watched; :meth:`unwatch` ends it."""
        if self._watch_stop is not None or self.closed_by:
            return
        try:
            fd = self.stream.fileno()
            mode = os.fstat(fd).st_mode
        except (AttributeError, OSError, ValueError):
            return
        if not (stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode) or (stat.S_ISCHR(mode) and os.isatty(fd))):
            return
        stop = self._watch_stop = threading.Event()

        def run() -> None:
            poller = select.poll()
            poller.register(fd, 0)                 # POLLERR, POLLHUP and POLLNVAL come unasked
            while not stop.is_set():
                try:
                    events = poller.poll(every_s * 1000)
                except OSError:
                    return
                for _, ev in events:
                    if ev & select.POLLNVAL:
                        return
                    if ev & (select.POLLERR | select.POLLHUP) and not stop.is_set():
                        self.lost("the terminal closed" if os.isatty(fd) else "the reader of the pipe is gone")
                        return

        threading.Thread(target=run, name=f"watch-{self.name}", daemon=True).start()

    def unwatch(self) -> None:
        if self._watch_stop is not None:
            self._watch_stop.set()
            self._watch_stop = None


def _why(e: BaseException) -> str:
    if isinstance(e, OSError) and e.errno == errno.EPIPE:
        return "the reader of the pipe is gone"
    if isinstance(e, OSError) and e.errno == errno.EIO:
        return "the terminal closed"
    if isinstance(e, OSError) and e.strerror:
        return e.strerror.lower()
    return str(e) or type(e).__name__


#: The process's standard output and error as the command line's consoles write them.
STDOUT = ConsoleStream("stdout")
STDERR = ConsoleStream("stderr")


def stream_of(console: Console | None) -> ConsoleStream | None:
    """The :class:`ConsoleStream` a console writes to, if it writes to one."""
    f = getattr(console, "_file", None)
    return f if isinstance(f, ConsoleStream) else None


def open_console(console: Console, fallback: Console | None = None) -> Console:
    """``console`` while its stream is open; else ``fallback`` (stderr for stdout) while that one is;
    else ``console`` (whose writes are then dropped)."""
    s = stream_of(console)
    if s is None or not s.closed:
        return console
    if fallback is None:
        fallback = Console(file=STDERR if s is STDOUT else STDOUT, stderr=s is STDOUT)
    f = stream_of(fallback)
    return fallback if f is None or not f.closed else console


def _f(x: float, fmt: str = ".0f", unit: str = "") -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:{fmt}}{unit}"


class LiveDisplay:
    def __init__(self, protocol, console: Console) -> None:
        self.protocol = protocol
        self.console = console
        self._live = Live(self, console=console, refresh_per_second=4, transient=True)

    def start(self) -> None:
        self._live.start()

    def stop(self) -> None:
        # A console on a ConsoleStream never raises for a closed terminal; another console
        # (a file a caller passed) must not stop the run's teardown either.
        with contextlib.suppress(OSError, ValueError):
            self._live.stop()

    def __rich__(self):
        st = self.protocol.status
        live = self.protocol.live
        target = []
        if st.target_trials is not None:
            target.append(f"{st.trials_done}/{st.target_trials} trials")
        else:
            target.append(f"{st.trials_done} trials")
        if st.target_bottles is not None:
            target.append(f"{st.bottles_done}/{st.target_bottles} bottles")
        head = Text.assemble(
            ("squeezelab collect ", "bold"), (f"agent {self.protocol.agent.name}  ", "cyan"),
            (", ".join(target), "green"),
        )
        t = Table.grid(padding=(0, 2))
        t.add_row("trial", f"{st.trial} (bottle {st.bottle}, #{st.trial_in_bottle} in it)", "state", st.state.value if st.state is not None else "—")
        gauge = live.pressure - st.p_rest if math.isfinite(st.p_rest) else math.nan
        t.add_row("t", _f(live.t, ".1f", " s"), "P - P_rest", _f(gauge, ".0f", " Pa"))
        t.add_row("opening", _f(live.width, ".2f", " mm"), "scale", _f(live.weight, ".1f", " g"))
        t.add_row("σ so far", _f(live.sigma.std, ".1f", " Pa"), "setpoint", _f(st.setpoint - st.p_rest, "+.0f", " Pa"))
        parts = [head, t]
        if st.message:
            parts.append(Text(st.message, style="dim"))
        return Panel(Group(*parts), expand=False, width=68)


def summary_table(results: Iterable, title: str = "trials") -> Table:
    t = Table(title=title)
    for col in ("trial", "bottle", "stop", "complete", "duration s", "σ Pa", "flow g/s", "fit RMSE g"):
        t.add_column(col, justify="right")
    for r in results:
        t.add_row(
            str(r.trial), f"{r.bottle}.{r.trial_in_bottle}", escape(r.stop_reason + (f" ({r.detail})" if r.detail else "")),
            "[red]LOST[/]" if getattr(r, "lost", False) else "yes" if r.complete else "[yellow]no[/]", _f(r.duration_s, ".1f"), _f(r.sigma_pa, ".1f"),
            _f(r.flow_g_s, ".2f"), _f(r.rmse_g, ".2f"),
        )
    return t


def report_outcome(console: Console, outcome) -> int:
    """Print how a run ended (what was lost, recovered, interrupted); return its exit code.

    0 when nothing was lost: a run that ran to its end, or one asked to stop (Ctrl-C,
    SIGTERM, SIGHUP, a closed terminal or standard output) -- the trial in progress, if
    there was one, is kept as interrupted; a stop before the first trial collected
    nothing and lost nothing, so it is 0 too.  1 when a trial or the manifest could not
    be written, or a fault that did not clear ended the run: such a run is never called
    complete.  The lines go to ``console`` while its stream is open, else to stderr."""
    console = open_console(console)
    for line in outcome.lost:
        console.print(f"[red]lost:[/] {escape(line)}", highlight=False, soft_wrap=True)
    if outcome.interrupted:
        console.print(f"[yellow]{escape(stop_line(outcome))}[/]", highlight=False, soft_wrap=True)
    elif outcome.stop_reason == "fault":
        console.print(f"[red]stopped on a fault that did not clear:[/] {escape(outcome.status.message)}",
                      highlight=False, soft_wrap=True)
    if not outcome.ok:
        console.print("[red]the run did not complete: see above[/]")
        return 1
    return 0


def stop_line(outcome) -> str:
    """What a requested stop did, as it happened: before the first trial, between trials, or in one."""
    reason = outcome.stop_reason or "interrupted"
    results = outcome.status.results
    rig_started = getattr(outcome, "rig_started", True)
    safe = "the rig was brought to its safe state" if rig_started else "the rig was not started"
    if getattr(outcome, "aborted", False):
        reason = f"{reason}, then aborted at once"
        safe = "only the squeeze was released (the bottle may still be inverted in the gripper)"
    if not results:
        return f"{reason} before the first trial: nothing was collected; {safe}"
    last = results[-1]
    kept = len([r for r in results if not getattr(r, "lost", False)])
    if last.stop_reason == "interrupted" and getattr(last, "lost", False):
        return (f"{reason}: the trial in progress (trial {last.trial}) could not be written (see above); "
                f"{kept} trial(s) kept; {safe}")
    if last.stop_reason == "interrupted":
        return (f"{reason}: the trial in progress (trial {last.trial}) was kept with complete = False "
                f"({kept} trial(s) kept in all); {safe}")
    return f"{reason} between trials: no trial was in progress; {kept} trial(s) kept; {safe}"
