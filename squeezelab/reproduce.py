"""``squeezelab reproduce``: the paper's whole study on one rig, and a report beside the paper's.

Stages, in order (each resumable: a finished stage is recorded in
``DIR/study.json`` with the parameters it ran with, and is skipped when run
again with the same parameters; a stage that did not finish is redone, a
training stage continues from its ``last.pt``):

1. ``manual``       -- manual trials, 5 people (the paper: 34 trials)
2. ``pi``           -- PI demonstrations, 42 trials from 5 bottles
3. ``teleop``       -- teleoperated demonstrations, 42 trials from 5 bottles
4. ``constant``     -- one constant-speed trial (0.6 mm/s from the start): the drift figure
5. ``train_pi``     -- ACT on the PI demonstrations
6. ``train_teleop`` -- ACT on the teleoperated ones, with the same config
7. ``eval_pi``      -- the PI policy, 32 trials from 4 bottles
8. ``eval_teleop``  -- the teleop policy, 32 trials from 4 bottles (same seed: same bottles)
9. ``report``       -- scores, figures and ``DIR/report.md``

The result is reported as measured.  The simulator was calibrated on the
demonstrations (PI, constant speed, teleop, manual) before any policy was
trained; nothing here adjusts anything after seeing the policies' scores.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from squeezelab import __version__, paper
from squeezelab.clock import utc_timestamp
from squeezelab.config import Config


@dataclass(frozen=True)
class StudyPlan:
    """How big each stage is; ``quick`` is the smoke-test size."""

    manual_people: int = paper.MANUAL_PEOPLE
    pi_trials: int = paper.DATASETS[paper.PI].n
    pi_bottles: int = paper.TRAIN_BOTTLES
    teleop_trials: int = paper.DATASETS[paper.TELEOP].n
    teleop_bottles: int = paper.TRAIN_BOTTLES
    constant_speed: float = paper.CONSTANT_SPEEDS_MM_S[0]
    eval_trials: int = paper.DATASETS[paper.ACT_PI].n
    eval_bottles: int = paper.EVAL_BOTTLES
    train_steps: int | None = None         # None: agents.act.steps
    quick: bool = False

    @classmethod
    def quick_plan(cls) -> "StudyPlan":
        return cls(manual_people=2, pi_trials=8, pi_bottles=1, teleop_trials=8, teleop_bottles=1,
                   eval_trials=3, eval_bottles=1, train_steps=150, quick=True)


STAGES = ("manual", "pi", "teleop", "constant", "train_pi", "train_teleop", "eval_pi", "eval_teleop", "report")


@dataclass
class StageRecord:
    done: bool
    params: str
    seconds: float = 0.0
    finished: str = ""
    summary: dict[str, Any] = field(default_factory=dict)


class Study:
    """Runs the stages, keeps ``study.json`` up to date, and shows the progress."""

    def __init__(self, cfg: Config, out: Path, plan: StudyPlan, seed: int, console: Console,
                 quiet: bool = False) -> None:
        self.cfg = cfg
        self.out = Path(out)
        self.plan = plan
        self.seed = seed
        self.console = console
        self.quiet = quiet
        self.state_path = self.out / "study.json"
        self.records: dict[str, StageRecord] = {}
        self._load()

    # ------------------------------------------------------------------ bookkeeping
    def _load(self) -> None:
        if self.state_path.exists():
            try:
                raw = json.loads(self.state_path.read_text(encoding="utf-8"))
                self.records = {k: StageRecord(**v) for k, v in raw.get("stages", {}).items()}
            except (json.JSONDecodeError, TypeError) as e:
                raise ValueError(f"{self.state_path}: unreadable study state ({e}); move it away to start over") from None

    def _save(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        data = {"software_version": __version__, "seed": self.seed, "plan": asdict(self.plan),
                "updated": utc_timestamp(), "stages": {k: asdict(v) for k, v in self.records.items()}}
        tmp = self.state_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=1), encoding="utf-8")
        tmp.replace(self.state_path)

    def params(self, stage: str) -> str:
        """What a stage depends on (its inputs and sizes); a change redoes it and what follows."""
        p = self.plan
        sizes = {
            "manual": (p.manual_people,), "pi": (p.pi_trials, p.pi_bottles),
            "teleop": (p.teleop_trials, p.teleop_bottles), "constant": (p.constant_speed,),
            "train_pi": (p.train_steps,), "train_teleop": (p.train_steps,),
            "eval_pi": (p.eval_trials, p.eval_bottles), "eval_teleop": (p.eval_trials, p.eval_bottles),
            "report": (),
        }[stage]
        upstream = {"train_pi": ["pi"], "train_teleop": ["teleop"], "eval_pi": ["train_pi"],
                    "eval_teleop": ["train_teleop"], "report": [s for s in STAGES if s != "report"]}.get(stage, [])
        key = json.dumps({"stage": stage, "sizes": sizes, "seed": self.seed, "config": self.cfg.to_json(),
                          "upstream": [self.params(u) for u in upstream]},
                         sort_keys=True)
        return hashlib.sha256(key.encode()).hexdigest()[:16]

    def is_done(self, stage: str) -> bool:
        r = self.records.get(stage)
        return bool(r and r.done and r.params == self.params(stage))

    def mark(self, stage: str, seconds: float, summary: dict[str, Any]) -> None:
        self.records[stage] = StageRecord(True, self.params(stage), round(seconds, 1), utc_timestamp(), summary)
        self._save()

    def folder(self, stage: str) -> Path:
        return self.out / {"train_pi": "ckpt_pi", "train_teleop": "ckpt_teleop"}.get(stage, stage)

    # ------------------------------------------------------------------ running
    def estimate_s(self, stage: str) -> float:
        """A rough duration for the progress display's time-left (seconds)."""
        p = self.plan
        steps = p.train_steps or self.cfg.agents.act.steps
        per_step = 0.75 if not p.quick else 0.5          # training, 2-core CPU, 72x96
        per_eval_trial = 25.0 if not p.quick else 15.0   # ~300 forward passes
        return {
            "manual": 3 * p.manual_people, "pi": 0.6 * p.pi_trials, "teleop": 0.6 * p.teleop_trials,
            "constant": 2, "train_pi": steps * per_step, "train_teleop": steps * per_step,
            "eval_pi": p.eval_trials * per_eval_trial, "eval_teleop": p.eval_trials * per_eval_trial,
            "report": 10,
        }[stage]

    def run(self, only: list[str] | None = None) -> Path:
        stages = [s for s in STAGES if only is None or s in only]
        todo = [s for s in stages if not self.is_done(s)]
        total = sum(self.estimate_s(s) for s in stages)
        done_w = sum(self.estimate_s(s) for s in stages if s not in todo)
        columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn())
        with Progress(*columns, console=self.console, disable=self.quiet, transient=False) as prog:
            overall = prog.add_task("study", total=total, completed=done_w)
            for stage in stages:
                if stage not in todo:
                    self.console.print(f"[dim]{stage}: done earlier, kept[/]")
                    continue
                weight = self.estimate_s(stage)
                task = prog.add_task(stage, total=1.0)

                def tick(fraction: float, task=task, weight=weight, base=prog.tasks[overall].completed) -> None:
                    fraction = min(max(fraction, 0.0), 1.0)
                    prog.update(task, completed=fraction)
                    prog.update(overall, completed=base + weight * fraction)

                t0 = time.perf_counter()
                summary = getattr(self, f"stage_{stage}")(tick)
                self.mark(stage, time.perf_counter() - t0, summary or {})
                tick(1.0)
                prog.update(task, visible=False)
                self.console.print(f"{stage}: done in {time.perf_counter() - t0:.0f} s "
                                   + (f"({_brief(summary)})" if summary else ""), highlight=False)
        return self.out / "report.md"

    # ------------------------------------------------------------------ collection stages
    def _fresh(self, stage: str) -> Path:
        """A stage that did not finish starts again from an empty folder."""
        d = self.folder(stage)
        if d.exists():
            shutil.rmtree(d)
        return d

    def _collect(self, stage: str, agent_name: str, trials: int | None, bottles: int | None, seed: int,
                 tick: Callable[[float], None], **kw: Any) -> dict[str, Any]:
        from squeezelab.agents.registry import make_agent
        from squeezelab.session import run_collection

        out = self._fresh(stage)
        cfg = self.cfg.model_copy(deep=True)
        cfg.seed = seed
        attrs: dict[str, Any] = {}
        if agent_name == "teleop":
            attrs["operator"] = cfg.rig.trigger.WHO       # who squeezes is the rig's trigger driver
        if agent_name == "constant":
            attrs["speed_mm_s"] = kw["speed"]
        agent = make_agent(agent_name, cfg, **kw)
        n = {"done": 0}

        def on_trial(_r: Any) -> None:
            n["done"] += 1
            tick(n["done"] / trials if trials else 0.5)

        outcome = asyncio.run(run_collection(cfg, agent, out, trials=trials, bottles=bottles, console=self.console,
                                             live=False, agent_attrs=attrs, on_trial=on_trial,
                                             needs_trigger=agent_name == "teleop"))
        return _results_summary(_checked(outcome))

    def stage_manual(self, tick: Callable[[float], None]) -> dict[str, Any]:
        from squeezelab.session import run_manual

        out = self._fresh("manual")
        cfg = self.cfg.model_copy(deep=True)
        cfg.seed = self.seed
        outcome = asyncio.run(run_manual(cfg, out, people=self.plan.manual_people, trials=None, console=self.console,
                                         live=False))         # who squeezes is the rig's hand driver
        return _results_summary(_checked(outcome))

    def stage_pi(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._collect("pi", "pi", self.plan.pi_trials, self.plan.pi_bottles, self.seed + 1, tick)

    def stage_teleop(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._collect("teleop", "teleop", self.plan.teleop_trials, self.plan.teleop_bottles, self.seed + 2,
                             tick)

    def stage_constant(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._collect("constant", "constant", 1, None, self.seed + 5, tick, speed=self.plan.constant_speed)

    # ------------------------------------------------------------------ learning stages
    def _train(self, stage: str, data: str, tick: Callable[[float], None]) -> dict[str, Any]:
        from squeezelab.training.act import TrainOptions, train

        out = self.folder(stage)
        act_cfg = self.cfg.agents.act.model_copy(deep=True)
        steps = self.plan.train_steps or act_cfg.steps
        act_cfg.steps = steps
        act_cfg.seed = self.seed
        resume = (out / "last.pt").exists()
        opts = TrainOptions(datasets=[self.folder(data)], out=out, cfg=act_cfg, resume=resume, steps=steps,
                            quiet=True, console=self.console, progress=lambda step, total: tick(step / total))
        r = train(opts)
        if r.interrupted:
            raise KeyboardInterrupt
        return {"steps": r.step, "best_val_l1": r.best_val_l1, "samples_per_s": round(r.samples_per_s, 1),
                "minutes": round(r.seconds / 60, 1)}

    def stage_train_pi(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._train("train_pi", "pi", tick)

    def stage_train_teleop(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._train("train_teleop", "teleop", tick)

    def _eval(self, stage: str, ckpt_stage: str, tick: Callable[[float], None]) -> dict[str, Any]:
        from squeezelab.agents.act.policy import ACTAgent, agent_options
        from squeezelab.session import run_collection

        out = self._fresh(stage)
        cfg = self.cfg.model_copy(deep=True)
        cfg.seed = self.seed + 3                     # the same bottles for both policies
        a = cfg.agents.act
        agent = ACTAgent.from_checkpoint(self.folder(ckpt_stage), **agent_options(a))
        agent.check_rig(cfg)
        attrs = agent.episode_attrs()
        trials = self.plan.eval_trials
        n = {"done": 0}

        def on_trial(_r: Any) -> None:
            n["done"] += 1
            tick(n["done"] / trials)

        outcome = asyncio.run(run_collection(cfg, agent, out, trials=trials, bottles=self.plan.eval_bottles,
                                             console=self.console, live=False, agent_attrs=attrs, on_trial=on_trial))
        s = _results_summary(_checked(outcome))
        lat = agent.latency_summary()
        if lat:
            s["policy_step_p50_ms"] = round(lat["p50_ms"], 1)
            s["policy_step_p99_ms"] = round(lat["p99_ms"], 1)
        return s

    def stage_eval_pi(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._eval("eval_pi", "train_pi", tick)

    def stage_eval_teleop(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._eval("eval_teleop", "train_teleop", tick)

    # ------------------------------------------------------------------ report
    def stage_report(self, tick: Callable[[float], None]) -> dict[str, Any]:
        from squeezelab.reproduce_report import write_report

        path = write_report(self)
        return {"report": str(path)}


def _checked(outcome: Any) -> list[Any]:
    """A stage's trials -- or the end of the study when the run was stopped or lost anything:
    a stage is recorded as done only when every trial of it was written."""
    from squeezelab.dataset import DatasetWriteError

    if outcome.interrupted:
        raise KeyboardInterrupt
    if not outcome.ok:
        raise DatasetWriteError("; ".join(outcome.lost) or f"the stage stopped: {outcome.stop_reason}")
    return outcome.status.results


def _results_summary(results: list[Any]) -> dict[str, Any]:
    sig = np.array([r.sigma_pa for r in results if r.complete and math.isfinite(r.sigma_pa)])
    out: dict[str, Any] = {"trials": len(results), "complete": int(sum(r.complete for r in results))}
    if len(sig):
        out.update(sigma_mean=round(float(sig.mean()), 1),
                   sigma_sd=round(float(sig.std(ddof=1)), 1) if len(sig) > 1 else 0.0,
                   sigma_best=round(float(sig.min()), 1))
    return out


def _brief(summary: dict[str, Any]) -> str:
    if "sigma_mean" in summary:
        return (f"{summary['complete']}/{summary['trials']} complete trials, σ {summary['sigma_mean']} ± "
                f"{summary['sigma_sd']} Pa, best {summary['sigma_best']}")
    return ", ".join(f"{k} {v}" for k, v in summary.items())
