"""A person squeezes the simulated Gello trigger from the keyboard, in real time.

The ``keyboard`` trigger (``rig.trigger.driver = "keyboard"``, or
``squeezelab collect --agent teleop --operator keyboard``) forces the
real-time clock on the simulated rig; the person watches a live view of the stream and the
pressure and nudges the trigger with the keys:

=====================  ==========================================
up arrow, ``k``, ``+``   squeeze a little (``rig.trigger.step``)
down arrow, ``j``, ``-`` ease off a little
page up, ``K``           squeeze a lot (``rig.trigger.big_step``)
page down, ``J``         ease off a lot
space                    release the trigger
``q``                    end the run, as Ctrl-C does
=====================  ==========================================

Keys are read by a thread from the terminal switched to *cbreak* mode (each
key arrives at once, no echo, Ctrl-C still interrupts); the event loop never
waits for it.  The terminal is restored when the operator is closed, and at
interpreter exit whatever happens.  The live view is drawn by rich on its own
refresh thread from the simulated world (the keyboard trigger exists only on
the simulated rig): a trigger bar, a drawing of the stream whose thickness
follows the flow (drops below the stream's continuity limit), the flow, and
the pressure above the resting pressure.
"""

from __future__ import annotations

import atexit
import os
import select
import signal
import sys
import threading
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from squeezelab.clock import Clock
from squeezelab.config import Config
from squeezelab.devices import DeviceError, DeviceStatus
from squeezelab.sim.devices import SimTrigger
from squeezelab.sim.engine import SimEngine

#: Key sequences (as bytes from the terminal) and what they do.
KEYS: dict[bytes, str] = {
    b"\x1b[A": "up", b"\x1bOA": "up", b"k": "up", b"+": "up", b"=": "up",
    b"\x1b[B": "down", b"\x1bOB": "down", b"j": "down", b"-": "down",
    b"\x1b[5~": "big up", b"K": "big up",
    b"\x1b[6~": "big down", b"J": "big down",
    b" ": "release",
    b"q": "quit", b"Q": "quit",
}
_LONGEST = max(len(k) for k in KEYS)
HELP = "↑/k squeeze · ↓/j ease off · PgUp/K PgDn/J big steps · space release · q quit"


class KeyboardOperator:
    """The trigger's source: its value is whatever the keys made it (0..1), ``step`` and
    ``big_step`` per press."""

    def __init__(self, cfg: Config, console: Console | None = None, fd: int | None = None,
                 step: float = 0.005, big_step: float = 0.05) -> None:
        self.step = step
        self.big_step = big_step
        self.w_grasp = cfg.grasp_width_mm
        self.w_min = cfg.safety.w_min_mm
        # The protocol lets an inverted bottle settle and reads P_rest before the trial starts.
        self.start_after_s = cfg.protocol.settle_s + cfg.protocol.average_s
        self._inverted_since: float | None = None
        self.console = console
        self.fd = fd
        self.value = 0.0
        self.presses = 0
        self.quit_requested = False
        self.world: Any = None
        self._buf = b""
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._saved_tty: list | None = None
        self._live: Live | None = None
        self._closed = False

    # ------------------------------------------------------------------ the trigger's source
    def __call__(self, t: float) -> float:
        return self.value

    # ------------------------------------------------------------------ keys
    def key(self, action: str) -> None:
        """Apply one key's action."""
        with self._lock:
            v = self.value
            if action == "up":
                v += self.step
            elif action == "down":
                v -= self.step
            elif action == "big up":
                v += self.big_step
            elif action == "big down":
                v -= self.big_step
            elif action == "release":
                v = 0.0
            elif action == "quit":
                self.quit_requested = True
            else:
                raise ValueError(f"unknown key action {action!r}")
            self.value = min(1.0, max(0.0, v))
            self.presses += 1
        if action == "quit":
            # Exactly what Ctrl-C does: the run's SIGINT handler finishes the trial and stops.
            os.kill(os.getpid(), signal.SIGINT)

    def feed(self, data: bytes) -> list[str]:
        """Parse bytes from the terminal into actions (an escape sequence may arrive split)."""
        done: list[str] = []
        buf = self._buf + data
        while buf:
            for n in range(min(_LONGEST, len(buf)), 0, -1):
                action = KEYS.get(buf[:n])
                if action is not None:
                    self.key(action)
                    done.append(action)
                    buf = buf[n:]
                    break
            else:
                if buf[:1] == b"\x1b" and len(buf) < _LONGEST and any(k.startswith(buf) for k in KEYS):
                    break               # the rest of an escape sequence is still on its way
                buf = buf[1:]           # a key with no meaning here
        self._buf = buf
        return done

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        fd = sys.stdin.fileno() if self.fd is None else self.fd
        self.fd = fd
        if os.isatty(fd):
            import termios
            import tty

            self._saved_tty = termios.tcgetattr(fd)
            atexit.register(self._restore_tty)
            tty.setcbreak(fd)
        self._stop.clear()
        self._thread = threading.Thread(target=self._read_keys, name="keyboard-operator", daemon=True)
        self._thread.start()
        if self.console is not None:
            self._live = Live(self, console=self.console, refresh_per_second=10, transient=False)
            self._live.start()

    def close(self) -> None:
        """Stop reading keys, stop the live view and give the terminal back as it was."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._live is not None:
            self._live.stop()
        self._restore_tty()

    def _restore_tty(self) -> None:
        saved, self._saved_tty = self._saved_tty, None
        if saved is not None and self.fd is not None:
            import termios

            try:
                termios.tcsetattr(self.fd, termios.TCSADRAIN, saved)
            except (OSError, termios.error):
                pass

    def _read_keys(self) -> None:
        fd = self.fd
        assert fd is not None
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(fd, 64)
            except (OSError, ValueError):
                return
            if not data:
                return                  # end of input
            self.feed(data)

    # ------------------------------------------------------------------ the live view
    def target_width(self) -> float:
        return self.w_grasp - self.value * (self.w_grasp - self.w_min)

    def _trial_hint(self, t: float, inverted: bool) -> str:
        if not inverted:
            self._inverted_since = None
        elif self._inverted_since is None:
            self._inverted_since = t
        since = None if self._inverted_since is None else t - self._inverted_since
        return _trial_hint_text(since, self.start_after_s)

    def __rich__(self) -> Panel:
        world = self.world
        v = self.value
        bar_w = 40
        n = int(round(v * bar_w))
        trig = Text.assemble(("█" * n, "bold cyan"), ("░" * (bar_w - n), "dim"), f"  {v:5.3f}")
        grid = Table.grid(padding=(0, 2))
        grid.add_row("trigger", trig)
        grid.add_row("opening", f"asks {self.target_width():5.1f} mm" + _measured(world))
        if world is not None:
            flow = world.stream_flow_g_s()
            rest = world.p_atm + world.flow_law.p_threshold
            gauge = world.p_open - rest
            orient = world.orient
            pose = "upside down" if orient >= 0.999 else ("upright" if orient <= 0.001 else "turning")
            grid.add_row("bottle", pose)
            grid.add_row("trial", self._trial_hint(world.t, orient >= 0.999))
            grid.add_row("flow", f"{flow:5.2f} g/s")
            grid.add_row("P − P_rest", f"{gauge:+7.0f} Pa  " + _gauge_bar(gauge))
            grid.add_row("scale", f"{world.pan_g:5.1f} g")
            stream = stream_drawing(flow, world.t, inverted=orient >= 0.999)
        else:
            stream = Text("")
        body = Table.grid(padding=(0, 4))
        body.add_row(stream, grid)
        return Panel(Group(body, Text(HELP, style="dim")), title="squeezelab teleop — keyboard operator",
                     expand=False)


def _trial_hint_text(inverted_for: float | None, start_after: float) -> str:
    if inverted_for is None:
        return "wait: the robot turns the bottle upside down (release the trigger)"
    left = start_after - inverted_for
    if left > 0:
        return f"settling: the gripper follows the trigger in about {left:3.1f} s"
    return "running: keep the stream thin and constant"


def _measured(world: Any) -> str:
    if world is None:
        return ""
    w = world.gripper.width if world.external_width is None else world.external_width
    return f", is {w:5.1f} mm"


def _gauge_bar(gauge: float, full_pa: float = 4000.0, width: int = 20) -> str:
    n = int(round(min(1.0, max(0.0, gauge / full_pa)) * width))
    return "▮" * n + "·" * (width - n)


def stream_drawing(flow_g_s: float, t: float, inverted: bool, rows: int = 9, drip_below: float = 0.45) -> Text:
    """The stream under the nozzle: its thickness follows the flow; below the
    continuity limit it breaks into falling drops."""
    lines = ["  ▄███▄  ", "   ▀▼▀   "] if inverted else ["   ▄▲▄   ", "  ▀███▀  "]
    out = Text("\n".join(lines) + "\n", style="bold")
    if not inverted or flow_g_s <= 0.0:
        out.append("\n" * (rows - 1) + ("  (no stream)" if inverted else "  (upright)"), style="dim")
        return out
    if flow_g_s < drip_below:
        spacing = max(2, int(round(1.0 / max(flow_g_s, 0.05))))
        shift = int(t * 8.0)
        for r in range(rows):
            out.append("    •    \n" if (r - shift) % spacing == 0 else "         \n", style="cyan")
        return out
    if flow_g_s < 1.0:
        glyph = "│"
    elif flow_g_s < 1.6:
        glyph = "┃"
    else:
        glyph = "█" * min(7, int(flow_g_s / 0.8))
    pad = (9 - len(glyph)) // 2
    for _ in range(rows):
        out.append(" " * pad + glyph + "\n", style="cyan")
    return out


class KeyboardTrigger(SimTrigger):
    """The ``keyboard`` trigger: the simulated Gello trigger, moved by a person at the keyboard
    (:class:`KeyboardOperator`), who watches its live view.  Needs a terminal; the rig
    config forces the real-time clock for it."""

    driver = "keyboard"

    def __init__(self, cfg: Config, clock: Clock, engine: SimEngine, console: Console | None = None,
                 fd: int | None = None) -> None:
        super().__init__(cfg, clock, engine)
        rc = cfg.rig.trigger
        self.operator = KeyboardOperator(cfg, console if console is not None else Console(), fd=fd,
                                         step=rc.step, big_step=rc.big_step)
        self.operator.world = engine.world
        self.source = self.operator

    @property
    def where(self) -> str:
        return "simulated trigger, keyboard"

    async def connect(self) -> None:
        fd = sys.stdin.fileno() if self.operator.fd is None else self.operator.fd
        if not (os.isatty(fd) and sys.stdout.isatty()):
            raise DeviceError("the keyboard trigger needs a terminal (stdin and stdout are not a TTY)",
                              "run it in a terminal, or use rig.trigger.driver = 'sim-operator'")
        self.operator.start()
        await super().connect()

    async def disconnect(self) -> None:
        self.operator.close()
        await super().disconnect()


async def probe(cfg: Any, clock: Clock, timeout: float) -> DeviceStatus:
    """``squeezelab devices``: the keyboard trigger is ready where there is a terminal to read keys from."""
    tty = sys.stdin.isatty() and sys.stdout.isatty()
    return DeviceStatus(kind="trigger", driver="keyboard", where="this terminal", connected=tty,
                        detail="keys move the simulated trigger" if tty else "stdin or stdout is not a terminal",
                        hint=None if tty else "run it in a terminal, or use rig.trigger.driver = 'sim-operator'")
