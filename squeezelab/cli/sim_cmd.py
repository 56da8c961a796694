"""``squeezelab sim calibrate``: the simulator's figures beside the paper's."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from squeezelab import paper
from squeezelab.cli import console, sim_app


@sim_app.command("calibrate")
def calibrate(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="rig config (TOML); default: the simulated rig"),
    seed: int = typer.Option(0, "--seed"),
    trials: int = typer.Option(paper.DATASETS[paper.PI].n, "--trials", help="PI trials (the paper: 42 from 5 bottles)"),
    bottles: int = typer.Option(paper.TRAIN_BOTTLES, "--bottles"),
    out: Optional[Path] = typer.Option(None, "--out", help="keep the trial files here (default: a temporary folder)"),
    set_: list[str] = typer.Option([], "--set", help="override a config value: section.key=value"),
) -> int:
    """Run PI and constant-speed trials on the simulated rig and print paper vs simulator."""
    from squeezelab.config import load_config
    from squeezelab.sim.calibrate import calibration_table, run_calibration

    cfg = load_config(config, overrides={"seed": seed, "rig.camera": {"driver": "none"}}, sets=set_)
    if not cfg.rig.all_sim:
        raise typer.BadParameter("calibration runs on the simulated rig only", param_hint="--config")
    report = run_calibration(cfg, trials=trials, bottles=bottles, out=out, console=console)
    console.print(calibration_table(report))
    return 0
