"""`squeezelab tune` on every bottle preset of the library, on the simulated rig, for several seeds.

Prints one markdown row per preset and seed: the tuned values, the validation (one bottle,
until the refill check finds it empty) of the tuned settings beside the current (paper)
settings, and the issue's targets (σ ≤ 35 Pa, median flow within 25 % of 1.2 g/s, every
trial ending on the scale, the bottle found empty; on the default bottle σ within 15 % of
the paper-calibrated gains').

    .venv/bin/python benchmarks/bench_tune.py [--presets a,b] [--seeds 0,1,2] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

from squeezelab.config import bottle_presets, load_config
from squeezelab.tune import TuneRefused, TuneSettings, tune


def _f(x: float, fmt: str) -> str:
    return "—" if not math.isfinite(x) else format(x, fmt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="", help="comma-separated (default: every shipped preset)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--target", type=float, default=1.2)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--keep-refill-threshold", dest="refill_for_flow", action="store_false",
                    help="without the tune's refill-check rule (TuneSettings.refill_for_flow, on by default)")
    args = ap.parse_args()
    presets = [p for p in args.presets.split(",") if p] or bottle_presets()
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = []
    print("| preset | seed | Kp | Ki | α | offset Pa | settle s | τ s | θ s | tuned σ Pa | σ max "
          "| flow g/s median [range] | on scale | empty | current σ Pa | current flow g/s | targets |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in presets:
        for seed in seeds:
            cfg = load_config(None, overrides={"seed": seed}, sets=[f"sim.bottle.preset={name}"])
            t0 = time.perf_counter()
            with tempfile.TemporaryDirectory() as tmp:
                try:
                    r = tune(cfg, settings=TuneSettings(target_flow_g_s=args.target,
                                                        refill_for_flow=args.refill_for_flow),
                             compare=True, workdir=Path(tmp))
                except TuneRefused as e:
                    print(f"| {name} | {seed} | refused: {e} |")
                    rows.append({"preset": name, "seed": seed, "refused": str(e)})
                    continue
            wall = time.perf_counter() - t0
            pi = r.tuned.agents.pi
            v, b = r.validation.summary(), r.baseline.summary()
            checks = r.checks(args.target)
            if name != "condiment-xanthan":
                checks.pop("σ within 15 % of the current settings'", None)
            missed = [k for k, ok in checks.items() if not ok]
            thr, thr0 = r.tuned.protocol.empty_threshold_pa, cfg.protocol.empty_threshold_pa
            refill = f" (below {thr:g} Pa)" if thr != thr0 else ""
            print(f"| {name} | {seed} | {pi.kp_mm_pa:.3g} | {pi.ki_mm_pa_s:.3g} | {pi.alpha:.4f} | "
                  f"{pi.setpoint_offset_pa:.0f} | {r.tuned.protocol.settle_s:g} | {r.ident.model.tau_s:.2g} | "
                  f"{r.ident.model.theta_s:.3f} | "
                  f"{_f(v['sigma_mean'], '.1f')} ± {_f(v['sigma_sd'], '.1f')} | {_f(v['sigma_max'], '.0f')} | "
                  f"{_f(v['flow_median'], '.2f')} [{_f(v['flow_min'], '.2f')}, {_f(v['flow_max'], '.2f')}] | "
                  f"{v['on_scale']}/{v['trials']} | {'yes' if v['bottles_empty'] else 'no'}{refill} | "
                  f"{_f(b['sigma_mean'], '.1f')} ± {_f(b['sigma_sd'], '.1f')} | {_f(b['flow_median'], '.2f')} | "
                  f"{'all met' if not missed else 'missed: ' + '; '.join(missed)} |", flush=True)
            rows.append({"preset": name, "seed": seed, "wall_s": wall, "tuned": v, "current": b,
                         "kp": pi.kp_mm_pa, "ki": pi.ki_mm_pa_s, "alpha": pi.alpha,
                         "offset_pa": pi.setpoint_offset_pa, "settle_s": r.tuned.protocol.settle_s,
                         "empty_threshold_pa": r.tuned.protocol.empty_threshold_pa,
                         "settle": r.ident.settle.__dict__ if r.ident.settle is not None else None,
                         "refinements": r.refinements, "heads": r.validation.heads,
                         "flows": r.validation.flow, "stops": r.validation.stops,
                         "model": r.ident.model.__dict__,
                         "notes": r.ident.notes, "rig_s": r.ident.rig_seconds, "missed": missed})
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1, default=float), encoding="utf-8")


if __name__ == "__main__":
    main()
