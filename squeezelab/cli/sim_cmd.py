"""``squeezelab sim calibrate``: the simulator's figures beside the paper's.

``--out`` keeps the run's trial files: one whole folder (:mod:`squeezelab.outputs`), written
under a temporary name beside it and published when the calibration ends, so the folder
holds exactly the trials the printed figures come from (never a previous run's added to
them); an existing one is replaced only with ``--overwrite``, a folder inside or around the
``--config`` file is refused."""

from __future__ import annotations

import contextlib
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
    out: Optional[Path] = typer.Option(None, "--out", help="keep the trial files here (default: a temporary folder); "
                                       "a new folder, or --overwrite"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing --out folder"),
    set_: list[str] = typer.Option([], "--set", help="override a config value: section.key=value"),
) -> int:
    """Run PI and constant-speed trials on the simulated rig and print paper vs simulator."""
    from squeezelab.config import load_config
    from squeezelab.outputs import publish_folder
    from squeezelab.sim.calibrate import calibration_table, run_calibration

    cfg = load_config(config, overrides={"seed": seed, "rig.camera": {"driver": "none"}}, sets=set_)
    if not cfg.rig.all_sim:
        raise typer.BadParameter("calibration runs on the simulated rig only", param_hint="--config")
    target = (publish_folder(out, overwrite=overwrite, inputs=[config] if config is not None else [])
              if out is not None else contextlib.nullcontext(None))
    with target as tmp:
        report = run_calibration(cfg, trials=trials, bottles=bottles, out=tmp, console=console)
        console.print(calibration_table(report))
    if out is not None:
        console.print(f"kept the trials in {out}", highlight=False)
    return 0
