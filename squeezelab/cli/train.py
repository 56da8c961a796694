"""``squeezelab train`` and ``squeezelab eval``: learn an ACT policy from trials, then run it.

``train`` reads trial folders written by ``collect`` and writes
``CKPT_DIR/best.pt`` and ``CKPT_DIR/last.pt`` (one training per folder at a time: a second
is refused, exit 2, naming the first; a full disk or a read-only folder is one line, exit 1;
Ctrl-C, SIGTERM and SIGHUP save ``last.pt`` and exit 0; ``--resume`` continues from
``last.pt``, or from ``best.pt`` alone with a fresh optimiser); ``eval`` runs the collection
protocol with the trained policy and writes the same trial files as
``collect`` (agent ``act``, with ``checkpoint_id``, ``checkpoint_path`` and
``trained_on`` attributes for scoring).  Both need the [act] extra (torch);
without it they print a one-line hint.  Multi-GPU / multi-machine training:
launch ``train`` with ``torchrun`` (docs/act.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import re
from pathlib import Path
from typing import Any, Optional

import numpy as np
import typer
from rich.markup import escape

from squeezelab.cli import app, console, err_console

_SIZE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def _parse_size(text: Optional[str]) -> Optional[tuple[int, int]]:
    if text is None:
        return None
    m = _SIZE.match(text)
    if not m:
        raise typer.BadParameter(f"{text!r}: expected HEIGHTxWIDTH, e.g. 72x96", param_hint="--image-size")
    return int(m.group(1)), int(m.group(2))


def _fail(message: str, code: int) -> typer.Exit:
    err_console.print(f"[red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


def _import_act() -> Any:
    """The ACT package's torch modules, or a one-line hint and exit 1 when torch is missing."""
    try:
        from squeezelab.agents.act import policy  # noqa: F401
        from squeezelab.training import act as train_mod
    except ModuleNotFoundError as e:
        if e.name == "torch":
            raise _fail(str(e), 1) from None
        raise
    return train_mod


@app.command()
def train(
    datasets: list[Path] = typer.Argument(..., help="dataset folder(s) written by `collect`"),
    out: Path = typer.Option(..., "--out", "-o", help="checkpoint folder (best.pt, last.pt)"),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="optimiser steps (default: agents.act.steps)"),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", min=1, help="samples per step per process"),
    device: str = typer.Option("cpu", "--device", help="cpu | cuda"),
    image_size: Optional[str] = typer.Option(None, "--image-size", help="model input HxW (default: the camera's)"),
    seed: Optional[int] = typer.Option(None, "--seed", help="split, initialisation and sampling seed"),
    resume: bool = typer.Option(False, "--resume", help="continue from CKPT_DIR/last.pt (or best.pt alone)"),
    pretrained_backbone: Optional[Path] = typer.Option(
        None, "--pretrained-backbone", help="torchvision ResNet18 state dict file (never downloaded)"),
    precision: Optional[str] = typer.Option(None, "--precision", help="auto | fp32 | bf16 (default: auto)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="config TOML; its agents.act table is used"),
    set_: list[str] = typer.Option([], "--set", help="override a config value, e.g. agents.act.lr=3e-5"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar; a line per validation"),
) -> int:
    """Train an ACT policy (ResNet18 + CVAE transformer) on complete trials; Ctrl-C, SIGTERM or SIGHUP saves last.pt."""
    from pydantic import ValidationError

    from squeezelab.config import ACTConfig, ConfigError, format_validation_error, load_config

    size = _parse_size(image_size)
    if resume:
        given = [flag for flag, v in (("--batch-size", batch_size), ("--image-size", size), ("--seed", seed),
                                      ("--pretrained-backbone", pretrained_backbone), ("--precision", precision),
                                      ("--config", config), ("--set", set_ or None)) if v is not None]
        if given:
            raise _fail(f"--resume continues last.pt's run with its settings; {', '.join(given)} cannot change "
                        "(only --steps, --device, --quiet)", 2)
    cfg = load_config(config, sets=set_)
    updates: dict[str, Any] = {}
    for key, value in (("steps", steps), ("batch_size", batch_size), ("image_size", size), ("seed", seed),
                       ("precision", precision)):
        if value is not None:
            updates[key] = value
    try:
        act_cfg = ACTConfig.model_validate({**cfg.agents.act.model_dump(), **updates})
    except ValidationError as e:            # one line naming the key, the value and its range
        raise ConfigError(format_validation_error(e, "command line", ACTConfig, prefix="agents.act")) from None
    mod = _import_act()
    from squeezelab.agents.act.checkpoint import CheckpointError
    from squeezelab.training.data import DatasetError
    from squeezelab.agents.act.runtime import RuntimeSetupError

    opts = mod.TrainOptions(datasets=list(datasets), out=out, cfg=act_cfg, device=device, resume=resume,
                            steps=steps, pretrained_backbone=pretrained_backbone, quiet=quiet, console=console)
    try:
        result = mod.train(opts)
    except DatasetError as e:
        raise _fail(str(e), 1) from None
    except (mod.TrainError, RuntimeSetupError, CheckpointError) as e:
        raise _fail(str(e), 2) from None
    if int(os.environ.get("RANK", "0")) != 0:          # under torchrun only rank 0 reports
        return 0
    best = "—" if not math.isfinite(result.best_val_l1) else f"{result.best_val_l1:.4f} at step {result.best_step}"
    with contextlib.suppress(OSError):          # the terminal may be gone (SIGHUP): the checkpoints are saved
        console.print(f"{'stopped' if result.interrupted else 'done'}: step {result.step}, last loss "
                      f"{result.last_loss:.4f}, best validation L1 {best}; {result.samples_per_s:.1f} samples/s; "
                      f"checkpoints in {out}", highlight=False)
    return 0


@app.command("eval")
def eval_cmd(
    checkpoint: Path = typer.Option(..., "--checkpoint", help="checkpoint folder (its best.pt) or file"),
    trials: Optional[int] = typer.Option(None, "--trials", "-n", min=1, help="stop after N trials"),
    bottles: Optional[int] = typer.Option(None, "--bottles", "-b", min=1, help="stop after N bottles are empty"),
    out: Path = typer.Option(Path("runs/eval"), "--out", "-o", help="dataset folder for the trials (appended)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="rig config (TOML); default: the simulated rig"),
    temporal_ensemble: Optional[float] = typer.Option(
        None, "--temporal-ensemble", help="ensemble overlapping chunks with weights exp(-COEFF*i) (ACT: 0.01)"),
    seed: Optional[int] = typer.Option(None, "--seed", help="random seed (simulator, P_init draws)"),
    realtime: bool = typer.Option(False, "--realtime", help="pace the simulated rig at wall-clock speed"),
    device: str = typer.Option("cpu", "--device", help="cpu | cuda"),
    set_: list[str] = typer.Option([], "--set", help="override a config value: section.key=value (repeatable)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no live display"),
    view: Optional[str] = typer.Option(
        None, "--view", help="live view in rerun: rerun (spawn a viewer) | rrd:FILE | connect:URL (extra [view])"),
) -> int:
    """Run the collection protocol with a trained ACT policy: one forward pass per control step."""
    from squeezelab.cli.collect import config_with_flags
    from squeezelab.display import summary_table
    from squeezelab.session import run_collection

    if temporal_ensemble is not None and not math.isfinite(temporal_ensemble):
        raise typer.BadParameter("must be a finite number", param_hint="--temporal-ensemble")
    cfg = config_with_flags(config, seed, realtime, set_)
    if trials is None and bottles is None:
        trials = 10
    _import_act()
    from squeezelab.agents.act.checkpoint import CheckpointError
    from squeezelab.agents.act.policy import ACTAgent, SpecMismatch, agent_options
    from squeezelab.agents.act.runtime import RuntimeSetupError

    a = cfg.agents.act
    coeff = temporal_ensemble if temporal_ensemble is not None else a.temporal_ensemble_coeff
    try:
        agent = ACTAgent.from_checkpoint(checkpoint, **{**agent_options(a), "temporal_ensemble_coeff": coeff},
                                         device=device)
        agent.check_rig(cfg)
    except (CheckpointError, SpecMismatch, RuntimeSetupError) as e:
        raise _fail(str(e), 2) from None
    if agent.runtime_note:
        err_console.print(f"[yellow]note:[/] {escape(agent.runtime_note)}", highlight=False, soft_wrap=True)
    if agent.runtime_choice:
        console.print(escape(agent.runtime_choice), highlight=False, soft_wrap=True)
    attrs = agent.episode_attrs()     # checkpoint, trained_on, runtime and precision: in every trial file
    console.print(f"ACT {agent.checkpoint_id} (trained on {agent.trained_on!r}, step {agent.meta.get('step')}) "
                  f"from {agent.path}; {agent.describe()}, "
                  + ("first action of each chunk" if coeff is None else f"temporal ensembling {coeff:g}"),
                  highlight=False)
    from squeezelab.cli.collect import _view_failed, close_view
    from squeezelab.cli.export import open_view_option
    from squeezelab.display import open_console, report_outcome

    observer = open_view_option(view)
    try:
        outcome = asyncio.run(run_collection(cfg, agent, out, trials=trials, bottles=bottles, console=console,
                                             live=not quiet, agent_attrs=attrs, observer=observer, reported=True))
    finally:
        view_error = close_view(observer)
    con = open_console(console, err_console)      # the summary to whatever is still open
    results = outcome.status.results
    con.print(summary_table(results, title=f"act ({agent.trained_on}): {len(results)} trial(s) in {out}"))
    sig = np.array([r.sigma_pa for r in results if r.complete and math.isfinite(r.sigma_pa)])
    if len(sig):
        con.print(f"σ over complete trials: {sig.mean():.1f} ± {sig.std(ddof=1) if len(sig) > 1 else 0:.1f} Pa "
                      f"(n = {len(sig)}); simulated {outcome.sim_seconds:.0f} s; overruns {outcome.overruns}")
    lat = agent.latency_summary()
    if lat:
        con.print(f"policy step: p50 {lat['p50_ms']:.1f} ms, p99 {lat['p99_ms']:.1f} ms, max {lat['max_ms']:.1f} ms "
                      f"over {int(lat['n'])} steps (control period {1000 / cfg.protocol.rate_hz:.1f} ms)",
                      highlight=False)
    raise typer.Exit(max(report_outcome(con, outcome), _view_failed(view_error)))
