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
    profile: str = typer.Option("cpu", "--profile", help="quick (smoke test, < 10 min) | cpu (72x96, sized for a "
                                "2-core CPU) | paper (340x480 and the paper's training budget; needs --device cuda)"),
    seeds: Optional[str] = typer.Option(None, "--seeds", help="several seeds, each a whole study in OUT/seed-<s>/: a "
                                        "count (3: seeds 0,1,2 from --seed) or a list (0,1,2); the report is over them"),
    seed: int = typer.Option(0, "--seed", help="base seed of every stage (with --seeds N: the first seed)"),
    budget_curve: Optional[str] = typer.Option(None, "--budget-curve", help="training budgets (steps) to evaluate, "
                                               "e.g. 1000,2500,10000, or auto (quick 50,100,150; cpu 500,1000,2500,"
                                               "10000; paper 10k,25k,50k,100k): one training to the largest, "
                                               "every budget kept on the way and evaluated"),
    generalise: Optional[str] = typer.Option(None, "--generalise", help="bottle presets (names or .toml paths, or "
                                             "all): the tuned PI teacher and both policies on each, a section of "
                                             "the report"),
    preset_trials: Optional[int] = typer.Option(None, "--preset-trials", min=1, help="trials per preset and agent "
                                                "(default: quick 3, else one bottle until empty)"),
    ablate: Optional[str] = typer.Option(None, "--ablate", help="inputs to leave out of Π_PI, one training each: "
                                         "image, tactile, opening (or all); a section of the report"),
    ablation_steps: Optional[int] = typer.Option(None, "--ablation-steps", min=1, help="steps of each ablation "
                                                 "training (default: the main budget; else one of --budget-curve)"),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda (default: the profile's; paper: cuda)"),
    quick: bool = typer.Option(False, "--quick", help="the same as --profile quick"),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="ACT training steps (default: the profile's)"),
    set_: list[str] = typer.Option([], "--set", help="override a config value: section.key=value (repeatable)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress display"),
) -> int:
    """Collect manual, PI and teleop demonstrations, train ACT on PI and on teleop, evaluate both, score, report."""
    from squeezelab.config import load_config
    from squeezelab.reproduce import (PROFILES, SeedStudies, Study, StudyPlan, duration_estimate, format_duration,
                                      parse_ablation, parse_budgets, parse_presets, parse_seeds, probe_step_s,
                                      MAX_STUDY_SEED)

    try:
        import torch  # noqa: F401
    except ModuleNotFoundError:
        console.print("[red]error:[/] reproduce trains ACT policies: pip install 'squeezelab[act,plot]'")
        raise typer.Exit(1)
    if quick:
        profile = "quick"
    if profile not in PROFILES:
        console.print(f"[red]error:[/] --profile {profile!r}: one of {', '.join(PROFILES)}")
        raise typer.Exit(2)
    prof = PROFILES[profile]
    try:
        seed_list = parse_seeds(seeds, base=seed) if seeds is not None else None
        if seed_list is None and not 0 <= seed <= MAX_STUDY_SEED:
            raise ValueError(f"--seed {seed}: a study seed is 0..{MAX_STUDY_SEED}")
        budgets = parse_budgets(budget_curve, prof) if budget_curve is not None else ()
        presets = parse_presets(generalise) if generalise is not None else ()
        ablated = parse_ablation(ablate) if ablate is not None else ()
    except ValueError as e:
        console.print(f"[red]error:[/] {e}")
        raise typer.Exit(2)
    cfg = load_config(config, overrides={"seed": seed}, sets=[*prof.sets, *set_])
    if not cfg.rig.all_sim:
        console.print("[yellow]note:[/] a real rig: every stage runs on the hardware in real time")
    plan = prof.plan
    if steps is not None:
        plan = StudyPlan(**{**plan.__dict__, "train_steps": steps})
    if budgets:
        plan = StudyPlan(**{**plan.__dict__, "budgets": budgets})
    extras: dict[str, object] = {"presets": presets, "ablate": ablated, "ablation_steps": ablation_steps}
    if preset_trials is not None:
        extras["preset_trials"] = preset_trials
    plan = StudyPlan(**{**plan.__dict__, **extras})
    if ablation_steps is not None and not ablated:
        console.print("[red]error:[/] --ablation-steps needs --ablate")
        raise typer.Exit(2)
    dev = device or prof.device
    from squeezelab.agents.act.runtime import RuntimeSetupError, resolve_device

    try:
        resolve_device(dev)
    except RuntimeSetupError as e:
        console.print(f"[red]error:[/] {e}" + (f" (the {profile} profile trains on a GPU; --device cpu runs it here, "
                                                "slowly)" if device is None else ""))
        raise typer.Exit(2)
    from squeezelab.training.act import off_grid_budgets

    off_grid = off_grid_budgets(plan.budgets, cfg.agents.act.val_every)
    if off_grid:
        console.print(f"[red]error:[/] --budget-curve {off_grid}: budgets must be multiples of agents.act.val_every "
                      f"({cfg.agents.act.val_every}), so each budget's best checkpoint is what a run of that length "
                      "keeps (--set agents.act.val_every=N)")
        raise typer.Exit(2)
    from squeezelab.reproduce import StudyError, lock_study
    from squeezelab.training.act import TrainError
    from squeezelab.training.data import DatasetError

    # One study per folder at a time: this command holds OUT's lock for the whole run (a second
    # reproduce into OUT is refused, exit 2, naming the holder) and alone writes its study.json;
    # each stage's folder is locked again by whoever writes it.
    lock = lock_study(out)
    try:
        if seed_list is not None:
            runner = SeedStudies(cfg, out, plan, seed_list, console, quiet=quiet, device=dev, lock=lock)
            first = runner.studies[0]
        else:
            runner = first = Study(cfg, out, plan, seed, console, quiet=quiet, device=dev, lock=lock)
        problem = first.plan_problem()
        if problem:
            console.print(f"[red]error:[/] {problem}", highlight=False)
            raise typer.Exit(2)
        n_studies = len(seed_list) if seed_list is not None else 1
        console.print(f"profile {profile}: {prof.summary}; {n_studies} seed(s); training {first.train_total:,} steps"
                      + (f", budgets {', '.join(f'{b:,}' for b in first.budget_list())}" if plan.budgets else "")
                      + f"; device {dev}", highlight=False)
        if profile == "paper" or dev != "cpu":
            console.print("timing a few training steps on this device for the estimate ...", highlight=False)
            step_s = probe_step_s(cfg, dev)
            studies = runner.studies if seed_list is not None else [first]
            est = sum(duration_estimate(s, step_s) for s in studies)
            console.print(f"estimated duration: {format_duration(est)} ({step_s * 1000:.0f} ms a training step on "
                          f"{dev}; evaluations and collection estimated)", highlight=False)
        report = runner.run()
    except KeyboardInterrupt:
        console.print("[yellow]interrupted: finished stages are kept; run the same command to continue[/]")
        raise typer.Exit(130)
    except (StudyError, TrainError, DatasetError, RuntimeSetupError) as e:
        console.print(f"[red]error:[/] {e}", highlight=False)
        raise typer.Exit(1)
    finally:
        lock.release()
    console.print(f"report: {report}")
    return 0
