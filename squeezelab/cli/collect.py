"""``squeezelab collect``: run the data-collection protocol and write one HDF5 file per trial."""

from __future__ import annotations

import asyncio
import math
import sys
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from rich.markup import escape

from squeezelab.cli import app, console, err_console
from squeezelab.config import ConfigError, load_config
from squeezelab.display import open_console


def config_with_flags(config: Optional[Path], seed: Optional[int], realtime: bool, set_: list[str],
                      extra: dict | None = None):
    overrides = dict(extra or {})
    if seed is not None:
        overrides["seed"] = seed
    if realtime:
        overrides["rig.clock"] = "realtime"
    return load_config(config, overrides=overrides, sets=set_)


@app.command()
def collect(
    agent: str = typer.Option("pi", "--agent", "-a", help="pi | constant | teleop | manual"),
    trials: Optional[int] = typer.Option(None, "--trials", "-n", min=1, help="stop after N trials"),
    bottles: Optional[int] = typer.Option(None, "--bottles", "-b", min=1, help="stop after N bottles are empty"),
    out: Path = typer.Option(Path("runs/collect"), "--out", "-o", help="dataset folder (created; new trials are appended)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="rig config (TOML); default: the simulated rig"),
    seed: Optional[int] = typer.Option(None, "--seed", help="random seed (simulator, P_init draws)"),
    realtime: bool = typer.Option(False, "--realtime", help="pace the simulated rig at wall-clock speed"),
    speed: Optional[float] = typer.Option(None, "--speed", help="closing speed for --agent constant (mm/s)"),
    operator: Optional[str] = typer.Option(
        None, "--operator", help="--agent teleop on the simulated trigger: model (default) | keyboard (you, in real time)"),
    people: Optional[int] = typer.Option(
        None, "--people", min=1, help="--agent manual: people, each with a full bottle squeezed until empty (default 5)"),
    set_: list[str] = typer.Option([], "--set", help="override a config value: section.key=value (repeatable)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no live display"),
    view: Optional[str] = typer.Option(
        None, "--view", help="live view in rerun: rerun (spawn a viewer) | rrd:FILE | connect:URL (extra [view])"),
) -> int:
    """Collect demonstrations: grasp, invert, squeeze to P_init, regulate at 15 Hz, stop at 25 g or W_min.

    --agent teleop: the Gello trigger drives the gripper (on the simulated rig the operator
    model squeezes it, or you with --operator keyboard).  --agent manual: people squeeze the
    bottle by hand, 10 s trials until each person's bottle is empty; only the pressure is recorded."""
    from squeezelab.agents.registry import AGENTS, make_agent
    from squeezelab.display import summary_table
    from squeezelab.session import run_collection

    if agent not in AGENTS:
        raise typer.BadParameter(f"unknown agent {agent!r} (choose from {', '.join(sorted(AGENTS))})",
                                 param_hint="--agent")
    if speed is not None and agent != "constant":
        raise typer.BadParameter("--speed is for --agent constant", param_hint="--speed")
    if speed is not None and (not math.isfinite(speed) or speed < 0):
        raise typer.BadParameter("must be a finite speed >= 0 mm/s", param_hint="--speed")
    if operator is not None and agent != "teleop":
        raise typer.BadParameter("--operator is for --agent teleop", param_hint="--operator")
    if operator is not None and operator not in OPERATORS:
        raise typer.BadParameter(f"unknown operator {operator!r} (choose from {', '.join(OPERATORS)})",
                                 param_hint="--operator")
    if people is not None and agent != "manual":
        raise typer.BadParameter("--people is for --agent manual", param_hint="--people")
    if agent == "manual" and bottles is not None:
        raise typer.BadParameter("manual trials run each person's bottle until it is empty: give --people",
                                 param_hint="--bottles")
    cfg = config_with_flags(config, seed, realtime, set_)
    if operator is not None:
        cfg = config_with_flags(config, seed, realtime, set_, extra=_operator_override(cfg, operator))
    if agent == "manual":
        if view is not None:
            raise typer.BadParameter("not for --agent manual (no gripper, no camera)", param_hint="--view")
        return _collect_manual(cfg, out, people=people, trials=trials, quiet=quiet)
    if trials is None and bottles is None:
        trials = 10
    from squeezelab.cli.export import open_view_option

    observer = open_view_option(view)       # before anything that needs closing
    a = make_agent(agent, cfg, speed=speed)
    attrs: dict = {"speed_mm_s": a.speed} if agent == "constant" else {}
    live = not quiet
    if agent == "teleop":
        trigger = _teleop_trigger(cfg)
        attrs["operator"] = cfg.rig.trigger.WHO
        # A driver that draws its own view (the keyboard) replaces the live display.
        live = live and not trigger.terminal
    try:
        outcome = asyncio.run(run_collection(
            cfg, a, out, trials=trials, bottles=bottles, console=console, live=live,
            agent_attrs=attrs, needs_trigger=agent == "teleop",
            observer=observer, reported=True,
        ))
    finally:
        view_error = close_view(observer)
    results = outcome.status.results
    con = open_console(console, err_console)      # the summary to whatever is still open
    con.print(summary_table(results, title=f"{agent}: {len(results)} trial(s) in {out}"))
    sig = np.array([r.sigma_pa for r in results if r.complete and math.isfinite(r.sigma_pa)])
    if len(sig):
        con.print(f"σ over complete trials: {sig.mean():.1f} ± {sig.std(ddof=1) if len(sig) > 1 else 0:.1f} Pa "
                  f"(n = {len(sig)}); simulated {outcome.sim_seconds:.0f} s; overruns {outcome.overruns}")
    raise typer.Exit(max(_report(outcome, out), _view_failed(view_error)))


def close_view(observer) -> Exception | None:
    """Close the ``--view`` observer; a view file that could not be written is returned, to be
    reported after the run's summary (the trials are kept either way)."""
    from squeezelab.outputs import OutputWriteError

    if observer is None:
        return None
    try:
        observer.close()
    except OutputWriteError as e:
        return e
    return None


def _view_failed(error: Exception | None) -> int:
    if error is None:
        return 0
    err_console.print(f"[red]write error:[/] {escape(str(error))} (the trials are kept)", highlight=False,
                      soft_wrap=True)
    return 1


def _report(outcome, out: Path) -> int:
    """How the run ended (:func:`~squeezelab.display.report_outcome`), and -- when stdout closed
    but the run stopped for another reason (a SIGHUP first, or its end) -- one line on
    stderr saying so and where the trials are."""
    from squeezelab.display import OUTPUT_CLOSED, STDOUT, report_outcome

    code = report_outcome(open_console(console, err_console), outcome)
    if STDOUT.closed and outcome.stop_reason != OUTPUT_CLOSED:
        err_console.print(f"[yellow]stdout closed ({STDOUT.closed_by}); the trials are in {escape(str(out))}[/]",
                          highlight=False, soft_wrap=True)
    return code


#: ``--operator``: a shortcut for the simulated trigger's driver (who squeezes it).
OPERATORS = {"model": "sim-operator", "keyboard": "keyboard"}


def _operator_override(cfg, operator: str) -> dict:
    """``--operator NAME`` as the config override it stands for (``rig.trigger.driver``)."""
    from squeezelab import registry

    if registry.spec_of(cfg.rig.trigger).real:
        raise typer.BadParameter(
            f"--operator drives the simulated trigger; this rig's trigger is the real {cfg.rig.trigger.driver!r} "
            f"(you squeeze it)", param_hint="--operator")
    return {"rig.trigger.driver": OPERATORS[operator]}


def _teleop_trigger(cfg):
    """The trigger's driver, checked for teleoperation: one is configured, and a terminal for one that needs it."""
    from squeezelab import registry

    spec = registry.spec_of(cfg.rig.trigger)
    if not spec.used:
        raise ConfigError(f"--agent teleop needs a trigger, but rig.trigger.driver = {spec.name!r} in {cfg.source}")
    if spec.terminal and not (sys.stdin.isatty() and sys.stdout.isatty()):
        raise typer.BadParameter(f"the {spec.name!r} trigger needs a terminal (stdin and stdout are not a TTY)",
                                 param_hint="--operator")
    return spec


def _collect_manual(cfg, out: Path, *, people: Optional[int], trials: Optional[int], quiet: bool) -> int:
    """``--agent manual``: each person squeezes a full bottle by hand in 10 s trials until it is empty."""
    from squeezelab import registry
    from squeezelab.display import summary_table
    from squeezelab.session import run_manual

    n_people = people if people is not None else cfg.agents.manual.people
    # Who squeezes is the rig's hand: simulated people on the simulated rig, the person at the terminal on the real one.
    hand = registry.spec_of(cfg.rig.hand)
    if hand.terminal and not sys.stdin.isatty():
        raise typer.BadParameter(f"the {hand.name!r} hand prompts a person on this terminal (stdin is not a TTY)",
                                 param_hint="--agent")
    outcome = asyncio.run(run_manual(cfg, out, people=n_people, trials=trials, console=console,
                                     live=not quiet and not hand.terminal, reported=True))
    results = outcome.status.results
    con = open_console(console, err_console)
    con.print(summary_table(results, title=f"manual: {len(results)} trial(s) from {n_people} people in {out}"))
    con.print(manual_table(results))
    sig = np.array([r.sigma_pa for r in results if r.complete and math.isfinite(r.sigma_pa)])
    if len(sig):
        con.print(f"σ over complete trials: {sig.mean():.0f} ± {sig.std(ddof=1) if len(sig) > 1 else 0:.0f} Pa "
                  f"(n = {len(sig)}, best {sig.min():.0f}, worst {sig.max():.0f}, "
                  f"{int((sig > 1000).sum())} above 1000 Pa); simulated {outcome.sim_seconds:.0f} s")
    raise typer.Exit(_report(outcome, out))


def manual_table(results):
    """Per person: trials, mean, best and worst σ of the complete trials."""
    from rich.table import Table

    t = Table(title="manual trials per person")
    for col in ("person", "trials", "σ mean Pa", "best", "worst", "> 1000 Pa"):
        t.add_column(col, justify="right")
    by: dict[int, list[float]] = {}
    for r in results:
        by.setdefault(r.bottle, [])
        if r.complete and math.isfinite(r.sigma_pa):
            by[r.bottle].append(r.sigma_pa)
    for person, sig in sorted(by.items()):
        a = np.array(sig)
        t.add_row(str(person), str(len(a)), f"{a.mean():.0f}" if len(a) else "—", f"{a.min():.0f}" if len(a) else "—",
                  f"{a.max():.0f}" if len(a) else "—", str(int((a > 1000).sum())))
    return t
