"""``squeezelab tune``: identify the bottle, set the PI teacher, validate; ``squeezelab generalise``:
σ per bottle preset for the PI teacher and trained policies.

Their outputs follow :mod:`squeezelab.outputs`: ``tune --out`` (the tuned rig config) is one
whole file, taken (locked, checked) before the tune starts and published only when it ends
well, never over an existing file without ``--overwrite`` nor over an input (``--config``);
``tune --keep`` is a folder of datasets, locked for the whole run and kept as written (a
refused tune leaves its identification trial there to look at); ``generalise --out`` is one
whole folder of trials, written aside and published at the end (``--overwrite`` replaces an
existing one), never inside an input (``--config``, a checkpoint, a preset file)."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape
from rich.table import Table

from squeezelab.cli import app, console, err_console


def _f(x: float, fmt: str) -> str:
    return "—" if x is None or not math.isfinite(x) else format(x, fmt)


@app.command()
def tune(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="rig config (TOML); default: the simulated rig"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="write the rig config with the tuned values here "
                                       "(a new file, or --overwrite; never the --config file)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing --out file"),
    trials: Optional[int] = typer.Option(
        None, "--trials", "-n", min=0, help="validation: at most N trials (default: until the bottle is found empty); 0: none"),
    target_flow: float = typer.Option(1.2, "--target-flow", help="flow on the scale the setpoint aims for (g/s)"),
    compare: bool = typer.Option(False, "--compare", help="validate the current settings too, on the same draws"),
    keep: Optional[Path] = typer.Option(None, "--keep", help="keep the identification and validation trials here "
                                        "(locked while the tune runs; trials are added as collect adds them)"),
    seed: Optional[int] = typer.Option(None, "--seed", help="random seed (simulator, P_init draws)"),
    realtime: bool = typer.Option(False, "--realtime", help="pace the simulated rig at wall-clock speed"),
    refill_for_flow: bool = typer.Option(
        True, "--refill-for-flow/--keep-refill-threshold",
        help="when validation trials end off the scale, raise the refill check's threshold to the head at rest "
             "below which the tuned setpoint cannot fill the scale before the timeout (default; docs/tuning.md)"),
    set_: list[str] = typer.Option([], "--set", help="override a config value: section.key=value (repeatable)"),
) -> int:
    """Identify the bottle at its working point (a relay test, ≤ 60 s), fit a model, set Kp, Ki, α
    (SIMC), the setpoint offset for the target flow and the grasp; validate; write the config."""
    from squeezelab.cli.collect import config_with_flags
    from squeezelab.outputs import check_not_input, lock_output, make_dir, publish_file, write_error
    from squeezelab.tune import TuneRefused, TuneSettings, config_text
    from squeezelab.tune import tune as run_tune

    if not (math.isfinite(target_flow) and target_flow > 0):
        raise typer.BadParameter("must be a flow > 0 g/s", param_hint="--target-flow")
    cfg = config_with_flags(config, seed, realtime, set_)
    s = TuneSettings(target_flow_g_s=target_flow, refill_for_flow=refill_for_flow)
    inputs = [config] if config is not None else []
    with contextlib.ExitStack() as held:
        # Both outputs are taken before the rig moves: a busy, existing or input --out fails now, not in an hour.
        tmp = held.enter_context(publish_file(out, overwrite=overwrite, inputs=inputs)) if out is not None else None
        if keep is not None:
            check_not_input(keep, inputs, "--keep")
            make_dir(keep)
            held.enter_context(lock_output(keep))
        try:
            result = run_tune(cfg, settings=s, trials=trials, compare=compare, workdir=keep)
        except TuneRefused as e:
            err_console.print(f"[red]tune refused:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None
        console.print(settings_table(result))
        console.print(model_lines(result), highlight=False)
        if result.validation is not None:
            console.print(validation_table(result))
            for name, ok in result.checks(target_flow).items():
                console.print(f"  {'[green]ok[/]' if ok else '[red]missed[/]'}  {escape(name)}", highlight=False)
        if tmp is not None:
            i = result.ident
            header = (f"# squeezelab tune on {cfg.source} (bottle {cfg.sim.bottle.preset!r}, seed {cfg.seed}):\n"
                      f"# FOPDT K = {i.model.gain_pa_per_mm_s:.4g} Pa per mm/s, tau = {i.model.tau_s:.3g} s, "
                      f"theta = {i.model.theta_s:.3f} s; SIMC tau_c = {i.gains['tauc_s']:.3f} s; "
                      f"target flow {target_flow:g} g/s; settle {result.tuned.protocol.settle_s:g} s from the rest "
                      f"pressure's drift after inverting (docs/tuning.md)")
            try:
                with open(tmp, "w", encoding="utf-8") as f:
                    f.write(config_text(result.tuned, header))
            except OSError as e:
                raise write_error(out, e) from None
    if out is not None:
        console.print(f"wrote {out} (use it as --config {out})", highlight=False)
    return 0


def settings_table(result) -> Table:
    cur, new = result.current, result.tuned
    t = Table(title=f"PI teacher for bottle {cur.sim.bottle.preset!r}")
    t.add_column("setting")
    t.add_column("current", justify="right")
    t.add_column("tuned", justify="right")
    a, b = cur.agents.pi, new.agents.pi
    t.add_row("Kp (mm/Pa)", f"{a.kp_mm_pa:.3g}", f"{b.kp_mm_pa:.3g}")
    t.add_row("Ki (mm/(Pa s))", f"{a.ki_mm_pa_s:.3g}", f"{b.ki_mm_pa_s:.3g}")
    t.add_row("alpha", f"{a.alpha:.4g}", f"{b.alpha:.4g}")
    t.add_row("setpoint offset (Pa over P_rest)", f"{a.setpoint_offset_pa:.0f}", f"{b.setpoint_offset_pa:.0f}")
    t.add_row("grasp width (mm)", f"{cur.grasp_width_mm:.1f}", f"{new.grasp_width_mm:.1f}")
    lo, hi = cur.protocol.p_init_window_pa
    lo2, hi2 = new.protocol.p_init_window_pa
    t.add_row("P_init window (Pa)", f"{lo:.0f} .. {hi:.0f}", f"{lo2:.0f} .. {hi2:.0f}")
    t.add_row("settle after inverting (s)", f"{cur.protocol.settle_s:g}", f"{new.protocol.settle_s:g}")
    if new.protocol.empty_threshold_pa != cur.protocol.empty_threshold_pa:
        t.add_row("refill check: empty below (Pa)", f"{cur.protocol.empty_threshold_pa:g}",
                  f"{new.protocol.empty_threshold_pa:g}")
    return t


def model_lines(result) -> str:
    i = result.ident
    m, g = i.model, i.gains
    lv = "; ".join(f"{x['mean_offset_pa']:.0f} Pa over P_rest: {_f(x['flow_g_s'], '.2f')} g/s" for x in i.levels)
    lines = [
        f"identified in {i.rig_seconds:.0f} s of regulation: noise {i.noise_pa:.0f} Pa, relay ±{i.relay['h_mm_s']:.2f} mm/s "
        f"around {i.relay['bias_mm_s']:.2f} mm/s, swing ±{i.relay['amp_pa']:.0f} Pa, period {i.relay['period_s']:.2f} s",
        f"model (closing speed → pressure): K = {m.gain_pa_per_mm_s:.4g} Pa per mm/s, τ = {m.tau_s:.3g} s, "
        f"θ = {m.theta_s:.3f} s (K/τ = {m.slope_pa_s_per_mm_s:.0f} Pa/s per mm/s, fit R² {m.r2:.2f})",
        f"SIMC: τc = {g['tauc_s']:.3f} s, Kc = {g['kc_mm_s_pa']:.3g} (mm/s)/Pa, τI = {g['ti_s']:.3f} s",
        f"flow: {lv}; exponent {i.flow_exponent:.2f}; head at rest {i.head_pa:.0f} Pa",
    ]
    st = i.settle
    if st is not None:
        lines.append(
            f"rest pressure after inverting ({st.record_s:.0f} s recorded): peak {st.peak_pa - i.p_upright:.0f} Pa, "
            f"{st.p_rest - i.p_upright:.0f} Pa at {st.settle_s:g} s, {st.end_pa - i.p_upright:.0f} Pa at the end "
            f"(over P_upright); settle {st.settle_s:g} s: drift {_f(st.drift_pa, '.0f')} Pa within the next "
            f"{result_horizon(result):g} s (tolerance {st.tol_pa:.0f} Pa){' — the bound' if st.capped else ''}")
    lines += [f"note: {n}" for n in i.notes]
    return "\n".join(lines)


def result_horizon(result) -> float:
    from squeezelab.tune import TuneSettings

    return (result.settings or TuneSettings()).settle_horizon_s


def validation_table(result) -> Table:
    t = Table(title="validation (PI trials on the rig in use)")
    for col in ("settings", "trials", "σ Pa mean ± sd", "σ max", "flow g/s median [range]", "stops", "bottle found empty"):
        t.add_column(col, justify="right")
    for v in (result.baseline, result.validation):
        if v is None:
            continue
        s = v.summary()
        t.add_row(v.label, str(s["trials"]), f"{_f(s['sigma_mean'], '.1f')} ± {_f(s['sigma_sd'], '.1f')}",
                  _f(s["sigma_max"], ".0f"),
                  f"{_f(s['flow_median'], '.2f')} [{_f(s['flow_min'], '.2f')}, {_f(s['flow_max'], '.2f')}]",
                  ", ".join(f"{k} {n}" for k, n in s["stops"].items()), "yes" if s["bottles_empty"] else "no")
    return t


@app.command()
def generalise(
    presets: str = typer.Option(..., "--presets", help="bottle presets (names or .toml paths), comma-separated"),
    checkpoint: list[str] = typer.Option(
        [], "--checkpoint", help="a trained policy as LABEL=CKPT (repeatable), e.g. pi=runs/ckpt_pi"),
    tuned: bool = typer.Option(True, "--tuned/--as-configured", help="tune the PI teacher on each preset first"),
    trials: Optional[int] = typer.Option(
        None, "--trials", "-n", min=1, help="trials per preset and agent (default: one bottle, until empty)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="rig config (TOML); default: the simulated rig"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="keep the trials here (one folder per preset and "
                                       "agent), published when the run ends; a new folder, or --overwrite"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing --out folder"),
    seed: Optional[int] = typer.Option(None, "--seed"),
    device: str = typer.Option("cpu", "--device", help="cpu | cuda (policies)"),
    set_: list[str] = typer.Option([], "--set", help="override a config value: section.key=value (repeatable)"),
) -> int:
    """σ per bottle preset: the PI teacher (tuned on each preset, or as configured) and each trained policy,
    in one table (the paper's future work: out-of-distribution bottles)."""
    from squeezelab.cli.collect import config_with_flags
    from squeezelab.config import load_config
    from squeezelab.outputs import publish_folder
    from squeezelab.tune import generalisation

    names = [p.strip() for p in presets.split(",") if p.strip()]
    if not names:
        raise typer.BadParameter("name at least one preset", param_hint="--presets")
    ckpts: dict[str, Path] = {}
    for item in checkpoint:
        if "=" not in item:
            raise typer.BadParameter(f"{item!r}: expected LABEL=CKPT", param_hint="--checkpoint")
        label, path = item.split("=", 1)
        ckpts[label.strip()] = Path(path)
    base = config_with_flags(config, seed, False, set_)

    def configure(name: str):
        # the preset replaces the config file's bottle; the command line's other sim.bottle keys still apply
        return load_config(config, overrides={"seed": seed} if seed is not None else {},
                           sets=[*set_, f"sim.bottle.preset={name}"])

    inputs = [p for p in (config, *ckpts.values(), *(Path(n) for n in names if n.endswith(".toml"))) if p is not None]
    # The trials go to a temporary folder beside --out, published whole when every preset has run.
    target = (publish_folder(out, overwrite=overwrite, inputs=inputs) if out is not None
              else contextlib.nullcontext(None))
    with target as tmp:
        rows = generalisation(base, names, ckpts, tuned=tuned, trials=trials, out=tmp, device=device,
                              console=console, configure=configure)
        console.print(generalisation_table(rows, base.seed))
    if out is not None:
        console.print(f"kept the trials in {out}", highlight=False)
    return 0


def generalisation_table(rows, seed: int) -> Table:
    t = Table(title=f"σ per bottle preset (seed {seed})")
    t.add_column("preset", no_wrap=True)
    t.add_column("agent", no_wrap=True)
    for col in ("trials", "σ Pa mean ± sd", "flow g/s median", "on the scale"):
        t.add_column(col, justify="right")
    t.add_column("note", overflow="fold")
    for r in rows:
        t.add_row(r["preset"], r["agent"], str(r.get("trials", 0)),
                  f"{_f(r.get('sigma_mean', math.nan), '.1f')} ± {_f(r.get('sigma_sd', math.nan), '.1f')}",
                  _f(r.get("flow_median", math.nan), ".2f"), f"{r.get('on_scale', 0)}/{r.get('trials', 0)}",
                  escape(r.get("note", "")))
    return t
