"""``squeezelab reproduce``: the whole study, resumable, with the paper's table beside ours."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from squeezelab.cli import app, console


@app.command()
def reproduce(
    out: Path = typer.Option(Path("runs/study"), "--out", "-o", help="study folder (finished stages are kept)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="rig config (TOML); default: the simulated rig"),
    seed: int = typer.Option(0, "--seed", help="base seed of every stage"),
    quick: bool = typer.Option(False, "--quick", help="a smoke test: fewer trials and training steps (< 10 min)"),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="ACT training steps (default: agents.act.steps)"),
    set_: list[str] = typer.Option([], "--set", help="override a config value: section.key=value (repeatable)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress display"),
) -> int:
    """Collect manual, PI and teleop demonstrations, train ACT on PI and on teleop, evaluate both, score, report."""
    from squeezelab.config import load_config
    from squeezelab.reproduce import Study, StudyPlan

    try:
        import torch  # noqa: F401
    except ModuleNotFoundError:
        console.print("[red]error:[/] reproduce trains ACT policies: pip install 'squeezelab[act,plot]'")
        raise typer.Exit(1)
    cfg = load_config(config, overrides={"seed": seed}, sets=set_)
    if not cfg.rig.all_sim:
        console.print("[yellow]note:[/] a real rig: every stage runs on the hardware in real time")
    plan = StudyPlan.quick_plan() if quick else StudyPlan()
    if steps is not None:
        plan = StudyPlan(**{**plan.__dict__, "train_steps": steps})
    from squeezelab.dataset import Dataset, describe_command

    # One study per folder at a time (each stage's dataset is locked again while it is written).
    lock = Dataset.open(out, describe_command())
    try:
        study = Study(cfg, out, plan, seed, console, quiet=quiet)
        report = study.run()
    except KeyboardInterrupt:
        console.print("[yellow]interrupted: finished stages are kept; run the same command to continue[/]")
        raise typer.Exit(130)
    finally:
        lock.close()
    console.print(f"report: {report}")
    return 0
