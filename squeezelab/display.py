"""The rich live display of a collection run, and the summary table at its end.

The display only reads the protocol's :class:`RunStatus` and the loop's live
statistics; it refreshes on its own (wall-clock) timer and never slows the run.
"""

from __future__ import annotations

import math
from typing import Iterable

from rich.console import Console, Group
from rich.live import Live
from rich.markup import escape
from rich.panel import Panel
from rich.table import Table
from rich.text import Text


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

    0 when nothing was lost (a requested stop included: its trial is kept as
    interrupted); 1 when a trial or the manifest could not be written, or a fault
    that did not clear ended the run."""
    for line in outcome.lost:
        console.print(f"[red]lost:[/] {escape(line)}", highlight=False, soft_wrap=True)
    if outcome.interrupted:
        console.print(f"[yellow]{outcome.stop_reason}: the trial in progress was kept with complete = False; "
                      "the rig was brought to its safe state[/]")
    elif outcome.stop_reason == "fault":
        console.print(f"[red]stopped on a fault that did not clear:[/] {escape(outcome.status.message)}",
                      highlight=False, soft_wrap=True)
    if not outcome.ok:
        console.print("[red]the run did not complete: see above[/]")
        return 1
    return 0
