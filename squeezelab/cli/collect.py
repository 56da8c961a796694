"""``squeezelab collect``: run the data-collection protocol and write one HDF5 file per trial."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from squeezelab.cli import app, console
from squeezelab.config import ConfigError, load_config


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
    set_: list[str] = typer.Option([], "--set", help="override a config value: section.key=value (repeatable)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no live display"),
) -> int:
    """Collect demonstrations: grasp, invert, squeeze to P_init, regulate at 15 Hz, stop at 25 g or W_min."""
    from squeezelab.agents.base import AGENTS, make_agent
    from squeezelab.display import summary_table
    from squeezelab.session import run_collection

    if agent not in AGENTS:
        raise typer.BadParameter(f"unknown agent {agent!r} (choose from {', '.join(sorted(AGENTS))})",
                                 param_hint="--agent")
    if speed is not None and agent != "constant":
        raise typer.BadParameter("--speed is for --agent constant", param_hint="--speed")
    if speed is not None and (not math.isfinite(speed) or speed < 0):
        raise typer.BadParameter("must be a finite speed >= 0 mm/s", param_hint="--speed")
    cfg = config_with_flags(config, seed, realtime, set_)
    if trials is None and bottles is None:
        trials = 10
    a = make_agent(agent, cfg, speed=speed)
    p_init_mode = cfg.agents.constant.p_init if agent == "constant" else None
    attrs = {"speed_mm_s": a.speed} if agent == "constant" else {}
    outcome = asyncio.run(run_collection(
        cfg, a, out, trials=trials, bottles=bottles, console=console, live=not quiet,
        agent_attrs=attrs, p_init_mode=p_init_mode,
    ))
    results = outcome.status.results
    console.print(summary_table(results, title=f"{agent}: {len(results)} trial(s) in {out}"))
    sig = np.array([r.sigma_pa for r in results if r.complete and math.isfinite(r.sigma_pa)])
    if len(sig):
        console.print(f"σ over complete trials: {sig.mean():.1f} ± {sig.std(ddof=1) if len(sig) > 1 else 0:.1f} Pa "
                      f"(n = {len(sig)}); simulated {outcome.sim_seconds:.0f} s; overruns {outcome.overruns}")
    if outcome.interrupted:
        console.print("[yellow]interrupted: the trial in progress was kept with complete = False[/]")
    return 0
