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

Optional stages (the paper's future work), before the report:

- ``gen_<preset>``         -- out-of-distribution bottles (``StudyPlan.presets``): on each bottle preset,
  the PI teacher tuned for it (``squeezelab tune``) and both policies, unchanged
  (:func:`squeezelab.tune.generalisation`);
- ``train_pi-no-<input>`` / ``eval_pi-no-<input>`` -- input ablation (``StudyPlan.ablate``): Π_PI
  trained again with the image, the tactile forces or the opening left out
  (``agents.act.drop_inputs``), for ``StudyPlan.ablation_steps`` (a budget the study evaluates
  Π_PI at, so the full-input policy at the same budget is the reference), and evaluated on the
  same bottles as Π_PI.

With a budget curve (``StudyPlan.budgets``) each training runs to the largest budget and keeps
the checkpoint of every budget on the way (:attr:`squeezelab.training.act.TrainOptions.snapshots`:
ACT's optimiser has no schedule, so the first k steps of a longer run are a k-step run), and
``eval_pi-b<k>`` / ``eval_teleop-b<k>`` evaluate each budget other than the main one.

Profiles (:data:`PROFILES`) size the study: ``quick`` (a smoke test), ``cpu`` (the default, sized
for a 2-core CPU) and ``paper`` (340x480 images and a training budget equivalent to the paper's
1.5 h on an RTX 4080, :data:`PAPER_TRAIN_STEPS`; needs a GPU).  :class:`SeedStudies` runs one
whole study per seed in ``DIR/seed-<s>/`` and writes ``DIR/report.md`` over the seeds.

Outputs (:mod:`squeezelab.outputs`): the command that drives a study holds ``DIR``'s lock
(``.DIR.lock`` beside it, :func:`lock_study`) for the whole run -- a second ``reproduce`` into
``DIR`` is refused, exit 2, naming the holder -- and alone writes ``DIR/study.json``, whole or
not at all.  Whoever writes a stage folder locks it: a collection stage's dataset lock
(``DIR/<stage>/.lock``, which :meth:`Study._fresh` also takes before removing an unfinished
stage), the training's lock on its checkpoint folder, ``gen_<preset>``'s ``.gen_<preset>.lock``.
The report and its figures are replaced atomically (a temporary beside each, renamed over it).

The result is reported as measured.  The simulator was calibrated on the
demonstrations (PI, constant speed, teleop, manual) before any policy was
trained; nothing here adjusts anything after seeing the policies' scores.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import math
import os
import re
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
from squeezelab.outputs import (
    OutputBusy, OutputLock, OutputRefused, OutputWriteError, atomic_write_text, lock_output, make_dir,
    try_lock_inner, write_error,
)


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
    #: training budgets (steps) of the budget curve; () for none.  The main budget is train_steps.
    budgets: tuple[int, ...] = ()
    profile: str = "cpu"
    #: bottle presets (names or .toml paths) of the generalisation stages; () for none
    presets: tuple[str, ...] = ()
    #: trials per preset and agent (None: one bottle, until the refill check finds it empty)
    preset_trials: int | None = None
    #: inputs left out of Π_PI, one training each ("image", "tactile", "opening"); () for none
    ablate: tuple[str, ...] = ()
    #: the ablation trainings' steps (None: the main budget); a budget Π_PI is evaluated at
    ablation_steps: int | None = None

    @classmethod
    def quick_plan(cls) -> "StudyPlan":
        return cls(manual_people=2, pi_trials=8, pi_bottles=1, teleop_trials=8, teleop_bottles=1,
                   eval_trials=3, eval_bottles=1, train_steps=150, quick=True, profile="quick", preset_trials=3)


#: What an ablation can leave out (``agents.act.drop_inputs``).
ABLATABLE = ("image", "tactile", "opening")


STAGES = ("manual", "pi", "teleop", "constant", "train_pi", "train_teleop", "eval_pi", "eval_teleop", "report")
POLICIES = ("pi", "teleop")

#: The paper's budget, "about 1.5 h on an NVIDIA RTX4080", in optimiser steps of batch 8 at 340x480.
#: One such step is 445 GFLOP (forward and backward, counted by torch.utils.flop_counter on the
#: default ACT); an RTX 4080 peaks at 48.7 TFLOP/s in TF32 (PyTorch's default for convolutions), and
#: a batch-8 model this size with its data loading sustains a fraction of that -- at 17 % (8.2 TFLOP/s,
#: 54 ms a step) 1.5 h is 100,000 steps, which is also LeRobot's default ACT training length.  The
#: range for 10-35 % is 60,000-200,000 steps; this is an estimate, not a measurement.
PAPER_TRAIN_STEPS = 100_000


@dataclass(frozen=True)
class Profile:
    """A named size of the whole study (``reproduce --profile``)."""

    name: str
    summary: str
    plan: StudyPlan
    sets: tuple[str, ...] = ()          # config overrides, as --set would give them
    device: str = "cpu"
    budget_curve: tuple[int, ...] = ()  # suggested budgets for --budget-curve auto


PROFILES: dict[str, Profile] = {
    "quick": Profile("quick", "smoke test of every stage (< 10 min on 2 CPU cores)", StudyPlan.quick_plan(),
                     sets=("agents.act.val_every=50",), budget_curve=(50, 100, 150)),
    "cpu": Profile("cpu", "the study at 72x96 sized for a 2-core CPU (about 1.5 h a seed without native bf16)",
                   StudyPlan(), budget_curve=(500, 1000, 2500, 10000)),
    "paper": Profile("paper", f"the paper's settings: 340x480 images, {PAPER_TRAIN_STEPS:,} training steps "
                     "(the paper's 1.5 h on an RTX 4080, estimated); needs a GPU",
                     StudyPlan(train_steps=PAPER_TRAIN_STEPS, profile="paper"),
                     sets=("rig.camera.height=340", "rig.camera.width=480"), device="cuda",
                     budget_curve=(10_000, 25_000, 50_000, PAPER_TRAIN_STEPS)),
}


def parse_seeds(text: str, base: int = 0) -> list[int]:
    """``"3"`` -> three seeds from ``base`` (0, 1, 2); ``"0,4,7"`` -> those seeds."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise ValueError(f"--seeds {text!r}: a count (3) or a comma-separated list of seeds (0,1,2)") from None
    if not values or any(v < 0 for v in values):
        raise ValueError(f"--seeds {text!r}: a count (3) or a comma-separated list of seeds (0,1,2)")
    if len(parts) == 1 and "," not in str(text):
        values = list(range(base, base + values[0]))
    elif len(set(values)) != len(values):
        raise ValueError(f"--seeds {text!r}: a seed is given twice")
    # each stage's seed is 10 * seed + offset (Study.stage_seed), a config seed (< 2**63)
    if any(v < 0 or v > MAX_STUDY_SEED for v in values):
        raise ValueError(f"--seeds {text!r} (from --seed {base}): a study seed is 0..{MAX_STUDY_SEED}")
    return values


#: the largest study seed: its stages' seeds (``10 * seed + 9`` at most) stay config seeds (< 2**63)
MAX_STUDY_SEED = (2**63 - 1 - 9) // 10


def parse_budgets(text: str, profile: Profile) -> tuple[int, ...]:
    """``"auto"`` -> the profile's suggestion; ``"1000,2500,10000"`` -> those budgets (steps)."""
    if text.strip() == "auto":
        return profile.budget_curve
    try:
        values = sorted({int(p) for p in text.split(",") if p.strip()})
    except ValueError:
        raise ValueError(f"--budget-curve {text!r}: training steps, e.g. 1000,2500,10000 (or auto)") from None
    if len(values) < 2 or values[0] < 1:
        raise ValueError(f"--budget-curve {text!r}: at least two budgets of 1 step or more")
    return tuple(values)


def parse_presets(text: str) -> tuple[str, ...]:
    """``"all"`` -> every shipped bottle preset; ``"ketchup-500,honey-bear"`` (or .toml paths) -> those.
    Each is checked to load; raises ValueError with one line otherwise."""
    from squeezelab.config import ConfigError, bottle_preset, bottle_presets, preset_label

    names = bottle_presets() if text.strip() == "all" else [p.strip() for p in text.split(",") if p.strip()]
    if not names:
        raise ValueError(f"--generalise {text!r}: bottle presets, e.g. ketchup-500,honey-bear (or all)")
    labels = [preset_label(n) for n in names]
    if len(set(labels)) != len(labels):
        raise ValueError(f"--generalise {text!r}: two presets share the name {_first_repeat(labels)!r}")
    for n in names:
        try:
            bottle_preset(n)
        except ConfigError as e:
            raise ValueError(f"--generalise: {e}") from None
    return tuple(names)


def parse_ablation(text: str) -> tuple[str, ...]:
    """``"all"`` -> image, tactile, opening; ``"image,tactile"`` -> those (one training each)."""
    names = list(ABLATABLE) if text.strip() == "all" else [p.strip() for p in text.split(",") if p.strip()]
    bad = [n for n in names if n not in ABLATABLE]
    if not names or bad:
        raise ValueError(f"--ablate {text!r}: inputs to leave out, any of {', '.join(ABLATABLE)} (or all)")
    if len(set(names)) != len(names):
        raise ValueError(f"--ablate {text!r}: an input is given twice")
    return tuple(names)


def _first_repeat(items: list[str]) -> str:
    seen: set[str] = set()
    for x in items:
        if x in seen:
            return x
        seen.add(x)
    return ""


class StudyError(ValueError):
    """A study folder that cannot be continued (unreadable study.json), or a stage that failed; one line."""


def lock_study(out: Path) -> OutputLock:
    """Take a study folder's lock (``.OUT.lock`` beside it) for this process: :class:`OutputBusy`,
    naming the holder, when another ``reproduce`` drives it."""
    return lock_output(out, what="reproduce")


def _clean_leftovers(folder: Path) -> None:
    """Under the study's lock: the temporaries a killed run left (study.json's, the report's)."""
    for pattern in (".study.json.*.tmp", ".report.md.*.tmp", "figures/.*.partial*"):
        for p in folder.glob(pattern):
            try:
                p.unlink()
            except OSError:
                pass


def stage_failure(stage: str, error: Exception, folder: Path) -> StudyError:
    """The one line for a stage that raised ``error``.

    squeezelab's own errors (``ValueError`` subclasses defined in squeezelab: a bad dataset, a
    checkpoint that cannot be read, a device the machine lacks) already say what is wrong in a line
    and get the stage's name in front. Anything else is a bug or an environment problem: its traceback
    is written to ``folder/<stage>.error.txt`` and the line says where. Finished stages and a stopped
    training's ``last.pt`` are kept either way, so the same command continues once it is fixed."""
    if isinstance(error, ValueError) and type(error).__module__.startswith("squeezelab"):
        return StudyError(f"{stage}: {error}")
    import traceback
    where = folder / f"{stage}.error.txt"
    text = "".join(traceback.format_exception(type(error), error, error.__traceback__))
    try:
        make_dir(folder)
        atomic_write_text(where, f"{utc_timestamp()} {stage}\n{text}")
        told = f"traceback in {where}"
    except (OutputWriteError, OutputRefused) as e:
        told = f"its traceback could not be written ({e})"
    first = (str(error).splitlines() or [""])[0][:300]
    return StudyError(f"{stage} failed: {type(error).__name__}: {first} ({told}); finished stages are kept, "
                      "run the same command to continue")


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
                 quiet: bool = False, device: str = "cpu", lock: OutputLock | None = None) -> None:
        self.cfg = cfg
        self.out = Path(out)
        self.plan = plan
        if not 0 <= int(seed) <= MAX_STUDY_SEED:
            raise StudyError(f"seed {seed}: a study seed is 0..{MAX_STUDY_SEED}")
        self.seed = seed
        self.console = console
        self.quiet = quiet
        self.device = device
        #: OUT's lock when the caller already holds it (the CLI); else :meth:`run` takes it
        self.lock = lock
        self.state_path = self.out / "study.json"
        self.records: dict[str, StageRecord] = {}
        self._load()

    # ------------------------------------------------------------------ what runs
    def stage_seed(self, offset: int) -> int:
        """The seed of one stage: ``10 * seed + offset`` (manual 0, PI 1, teleop 2, evaluations 3,
        constant 5), so the stages of different study seeds never share draws."""
        return 10 * self.seed + offset

    @property
    def main_steps(self) -> int:
        return self.plan.train_steps or self.cfg.agents.act.steps

    @property
    def train_total(self) -> int:
        """Steps each training runs: the main budget, or the largest of the budget curve."""
        return max((self.main_steps, *self.plan.budgets))

    @property
    def extra_budgets(self) -> list[int]:
        """The budget-curve budgets evaluated in stages of their own (all but the main one)."""
        return [b for b in sorted(set(self.plan.budgets)) if b != self.main_steps]

    @property
    def ablation_budget(self) -> int:
        """Steps of each ablation training: ``plan.ablation_steps`` or the main budget."""
        return self.plan.ablation_steps or self.main_steps

    def plan_problem(self) -> str | None:
        """Why this plan cannot run (one line), or None."""
        from squeezelab.config import ConfigError, with_bottle_preset

        for preset in self.plan.presets:
            try:
                with_bottle_preset(self.cfg, preset)
            except ConfigError as e:
                return f"--generalise: {e}"
        if self.plan.ablate and self.ablation_budget not in self.budget_list():
            return (f"--ablation-steps {self.ablation_budget}: the ablations are compared with Π_PI at the same "
                    f"budget, and Π_PI is evaluated at {', '.join(map(str, self.budget_list()))} steps (add it to "
                    "--budget-curve)")
        return None

    def preset_stage(self, preset: str) -> str:
        from squeezelab.config import preset_label

        return f"gen_{preset_label(preset)}"

    def stage_preset(self, stage: str) -> str:
        """The preset (as the plan names it) that a ``gen_<label>`` stage runs on."""
        return next(x for x in self.plan.presets if self.preset_stage(x) == stage)

    @staticmethod
    def ablation_stage(kind: str, dropped: str) -> str:
        """``train`` or ``eval`` stage of the ablation that leaves ``dropped`` out."""
        return f"{kind}_pi-no-{dropped}"

    @property
    def stages(self) -> list[str]:
        extra = [f"eval_{pol}-b{b}" for b in self.extra_budgets for pol in POLICIES]
        gen = [self.preset_stage(p) for p in self.plan.presets]
        abl = [self.ablation_stage(k, d) for d in self.plan.ablate for k in ("train", "eval")]
        return [*STAGES[:-1], *extra, *gen, *abl, STAGES[-1]]

    def checkpoint(self, policy: str, budget: int | None = None) -> Path:
        """The checkpoint folder an evaluation of ``policy`` at ``budget`` steps loads."""
        from squeezelab.training.act import snapshot_dir

        folder = self.folder(f"train_{policy}")
        budget = budget or self.main_steps
        return snapshot_dir(folder, budget) if self.plan.budgets else folder

    # ------------------------------------------------------------------ bookkeeping
    def _load(self) -> None:
        if self.state_path.exists():
            try:
                raw = json.loads(self.state_path.read_text(encoding="utf-8"))
                self.records = {k: StageRecord(**v) for k, v in raw.get("stages", {}).items()}
            except (json.JSONDecodeError, TypeError) as e:
                raise StudyError(f"{self.state_path}: unreadable study state ({e}); move it away to start over") from None

    def _save(self) -> None:
        """study.json, whole or not at all; only the run holding the study's lock gets here."""
        make_dir(self.out)
        data = {"software_version": __version__, "seed": self.seed, "plan": asdict(self.plan), "device": self.device,
                "updated": utc_timestamp(), "stages": {k: asdict(v) for k, v in self.records.items()}}
        atomic_write_text(self.state_path, json.dumps(data, indent=1))

    def params(self, stage: str) -> str:
        """What a stage depends on (its inputs and sizes); a change redoes it and what follows.

        An evaluation depends on the checkpoint it loads -- the training data, config, seed and
        the budget -- not on the other budgets the training keeps, so adding a budget to the
        curve redoes (continues) the trainings but no evaluation already made."""
        p = self.plan
        evals = [s for s in self.stages if s.startswith("eval_")]
        if stage.startswith("gen_") or _dropped(stage):
            return self._extra_params(stage)
        stage_kind, budget = _split_budget(stage)
        sizes: tuple[Any, ...] = {
            "manual": (p.manual_people,), "pi": (p.pi_trials, p.pi_bottles),
            "teleop": (p.teleop_trials, p.teleop_bottles), "constant": (p.constant_speed,),
            "train_pi": (self.train_total, p.budgets), "train_teleop": (self.train_total, p.budgets),
            "eval_pi": (p.eval_trials, p.eval_bottles), "eval_teleop": (p.eval_trials, p.eval_bottles),
            "report": (),
        }[stage_kind]
        if stage_kind.startswith("eval_"):
            policy = stage_kind[len("eval_"):]
            sizes = (*sizes, self._checkpoint_key(policy, budget or self.main_steps))
        upstream = {"train_pi": ["pi"], "train_teleop": ["teleop"],
                    "report": [s for s in self.stages if s != "report"]}.get(stage_kind, [])
        key = json.dumps({"stage": stage_kind, "sizes": sizes, "seed": self.seed, "config": self.cfg.to_json(),
                          "upstream": [self.params(u) for u in upstream],
                          **({"evals": evals} if stage == "report" else {})},
                         sort_keys=True)
        return hashlib.sha256(key.encode()).hexdigest()[:16]

    def _extra_params(self, stage: str) -> str:
        """The parameters of a generalisation or ablation stage (see :meth:`params`)."""
        p = self.plan
        dropped = _dropped(stage)
        if stage.startswith("gen_"):
            preset = self.stage_preset(stage)
            sizes: tuple[Any, ...] = (preset, p.preset_trials, self._checkpoint_key("pi", self.main_steps),
                                      self._checkpoint_key("teleop", self.main_steps))
            upstream: list[str] = []
        elif stage.startswith("train_"):
            sizes, upstream = (self.ablation_budget, dropped), ["pi"]
        else:
            sizes, upstream = (p.eval_trials, p.eval_bottles, self._ablation_key(str(dropped))), []
        key = json.dumps({"stage": stage, "sizes": sizes, "seed": self.seed, "config": self.cfg.to_json(),
                          "upstream": [self.params(u) for u in upstream]}, sort_keys=True)
        return hashlib.sha256(key.encode()).hexdigest()[:16]

    def _ablation_key(self, dropped: str) -> str:
        key = json.dumps({"data": self.params("pi"), "config": self.cfg.to_json(), "seed": self.seed,
                          "budget": self.ablation_budget, "drop": dropped}, sort_keys=True)
        return hashlib.sha256(key.encode()).hexdigest()[:16]

    def _checkpoint_key(self, policy: str, budget: int) -> str:
        """What a checkpoint is made of: its data stage, the config, the seed and its budget."""
        key = json.dumps({"data": self.params(policy), "config": self.cfg.to_json(), "seed": self.seed,
                          "budget": budget, "snapshot": bool(self.plan.budgets)}, sort_keys=True)
        return hashlib.sha256(key.encode()).hexdigest()[:16]

    def is_done(self, stage: str) -> bool:
        r = self.records.get(stage)
        return bool(r and r.done and r.params == self.params(stage))

    def mark(self, stage: str, seconds: float, summary: dict[str, Any]) -> None:
        self.records[stage] = StageRecord(True, self.params(stage), round(seconds, 1), utc_timestamp(), summary)
        self._save()

    def folder(self, stage: str) -> Path:
        if stage.startswith("train_"):
            return self.out / ("ckpt_" + stage[len("train_"):])      # ckpt_pi, ckpt_teleop, ckpt_pi-no-image
        return self.out / stage

    def eval_stage(self, policy: str, budget: int | None = None) -> str:
        """The stage that evaluates ``policy`` at ``budget`` steps (None or the main budget: eval_<policy>)."""
        if budget is None or budget == self.main_steps:
            return f"eval_{policy}"
        return f"eval_{policy}-b{budget}"

    def budget_list(self) -> list[int]:
        """Every budget evaluated, the main one included, ascending."""
        return sorted({self.main_steps, *self.plan.budgets})

    # ------------------------------------------------------------------ running
    def estimate_s(self, stage: str) -> float:
        """A rough duration for the progress display's time-left (seconds)."""
        p = self.plan
        steps = self.train_total
        per_step = 0.75 if not p.quick else 0.5          # training, 2-core CPU, 72x96
        per_eval_trial = 25.0 if not p.quick else 15.0   # ~300 forward passes
        if stage.startswith("eval_"):
            return p.eval_trials * per_eval_trial
        if stage.startswith("gen_"):                     # the tune, then three agents on a bottle
            return 40 + 3 * (p.preset_trials or 8) * per_eval_trial
        if _dropped(stage):
            return self.ablation_budget * per_step
        return {
            "manual": 3 * p.manual_people, "pi": 0.6 * p.pi_trials, "teleop": 0.6 * p.teleop_trials,
            "constant": 2, "train_pi": steps * per_step, "train_teleop": steps * per_step,
            "eval_pi": p.eval_trials * per_eval_trial, "eval_teleop": p.eval_trials * per_eval_trial,
            "report": 10,
        }[stage]

    def run(self, only: list[str] | None = None) -> Path:
        """Run every stage not done yet, holding the study folder's lock (taken here unless the caller
        holds it); returns the report's path."""
        own = lock_study(self.out) if self.lock is None or not self.lock.held else None
        try:
            _clean_leftovers(self.out)
            return self._run(only)
        finally:
            if own is not None:
                own.release()

    def _run(self, only: list[str] | None) -> Path:
        stages = [s for s in self.stages if only is None or s in only]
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
                try:
                    summary = self._stage_function(stage)(tick)
                except (StudyError, OutputBusy, OutputRefused, OutputWriteError):
                    raise                 # already one line naming the path
                except Exception as e:  # noqa: BLE001 - one line naming the stage, the traceback kept
                    raise stage_failure(stage, e, self.out) from e
                self.mark(stage, time.perf_counter() - t0, summary or {})
                tick(1.0)
                prog.update(task, visible=False)
                self.console.print(f"{stage}: done in {time.perf_counter() - t0:.0f} s "
                                   + (f"({_brief(summary)})" if summary else ""), highlight=False)
        return self.out / "report.md"

    def _stage_function(self, stage: str) -> Callable[[Callable[[float], None]], dict[str, Any]]:
        dropped = _dropped(stage)
        if dropped and stage.startswith("train_"):
            return lambda tick: self._train(stage, "pi", tick, steps=self.ablation_budget, drop=dropped)
        if dropped:
            return lambda tick: self._eval(stage, "pi", self.ablation_budget, tick,
                                           checkpoint=self.folder(self.ablation_stage("train", dropped)))
        if stage.startswith("gen_"):
            preset = self.stage_preset(stage)
            return lambda tick: self._generalise(stage, preset, tick)
        kind, budget = _split_budget(stage)
        if budget is not None:
            policy = kind[len("eval_"):]
            return lambda tick: self._eval(stage, policy, budget, tick)
        return getattr(self, f"stage_{stage}")

    # ------------------------------------------------------------------ collection stages
    def _fresh(self, stage: str) -> Path:
        """A stage that did not finish starts again from an empty folder -- never one another run is
        writing: the folder's own dataset lock is taken before it is removed (:class:`OutputBusy`)."""
        d = self.folder(stage)
        if d.exists():
            inner = try_lock_inner(d) if d.is_dir() else None
            try:
                if d.is_dir() and not d.is_symlink():
                    shutil.rmtree(d)
                else:
                    d.unlink()
            except OSError as e:
                raise write_error(d, e, "cannot remove the unfinished stage") from None
            finally:
                if inner is not None:
                    inner.release()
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
        cfg.seed = self.stage_seed(0)
        outcome = asyncio.run(run_manual(cfg, out, people=self.plan.manual_people, trials=None, console=self.console,
                                         live=False))         # who squeezes is the rig's hand driver
        return _results_summary(_checked(outcome))

    def stage_pi(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._collect("pi", "pi", self.plan.pi_trials, self.plan.pi_bottles, self.stage_seed(1), tick)

    def stage_teleop(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._collect("teleop", "teleop", self.plan.teleop_trials, self.plan.teleop_bottles,
                             self.stage_seed(2), tick)

    def stage_constant(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._collect("constant", "constant", 1, None, self.stage_seed(5), tick,
                             speed=self.plan.constant_speed)

    # ------------------------------------------------------------------ learning stages
    def _train(self, stage: str, data: str, tick: Callable[[float], None], steps: int | None = None,
               drop: str | None = None) -> dict[str, Any]:
        """Train ACT on a data stage's trials: the main trainings (to the largest budget, keeping
        every budget's checkpoint), or an ablation (``drop``: one input left out, ``steps`` steps)."""
        from squeezelab.training.act import TrainOptions, train

        out = self.folder(stage)
        act_cfg = self.cfg.agents.act.model_copy(deep=True)
        steps = steps or self.train_total
        act_cfg.steps = steps
        act_cfg.seed = self.seed
        if drop is not None:
            act_cfg.drop_inputs = (drop,)
        resume = (out / "last.pt").exists() or (out / "best.pt").exists()   # train resumes from either
        snapshots = tuple(self.budget_list()) if self.plan.budgets and drop is None else ()
        opts = TrainOptions(datasets=[self.folder(data)], out=out, cfg=act_cfg, resume=resume, steps=steps,
                            quiet=True, console=self.console, progress=lambda step, total: tick(step / total),
                            device=self.device, snapshots=snapshots)
        r = train(opts)
        if r.interrupted:
            raise KeyboardInterrupt
        return {"steps": r.step, "best_val_l1": r.best_val_l1, "samples_per_s": round(r.samples_per_s, 1),
                "minutes": round(r.seconds / 60, 1)}

    def stage_train_pi(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._train("train_pi", "pi", tick)

    def stage_train_teleop(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._train("train_teleop", "teleop", tick)

    def _eval(self, stage: str, policy: str, budget: int | None, tick: Callable[[float], None],
              checkpoint: Path | None = None) -> dict[str, Any]:
        from squeezelab.agents.act.policy import ACTAgent, agent_options
        from squeezelab.session import run_collection

        out = self._fresh(stage)
        cfg = self.cfg.model_copy(deep=True)
        cfg.seed = self.stage_seed(3)                 # the same bottles for both policies and every budget
        a = cfg.agents.act
        ckpt = checkpoint or self.checkpoint(policy, budget)
        if checkpoint is None:
            reused = self._reuse_eval(stage, policy, ckpt, out, cfg.seed)
            if reused is not None:
                tick(1.0)
                return {**reused, "budget_steps": budget or self.main_steps}
        agent = ACTAgent.from_checkpoint(ckpt, **agent_options(a), device=self.device)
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
        s["budget_steps"] = budget or self.main_steps
        lat = agent.latency_summary()
        if lat:
            s["policy_step_p50_ms"] = round(lat["p50_ms"], 1)
            s["policy_step_p99_ms"] = round(lat["p99_ms"], 1)
        return s

    def _reuse_eval(self, stage: str, policy: str, ckpt: Path, out: Path, seed: int) -> dict[str, Any] | None:
        """The trials of a finished evaluation of the same weights, copied into ``out``, or None.

        A budget whose validation L1 did not improve since a smaller budget keeps that budget's
        checkpoint (or the main budget keeps a budget-curve one): the same weights on the same
        draws (every evaluation of a study runs the same bottles) would only run the same trials
        again. The source is an evaluation stage of the same policy that is done at the current
        plan and config, whose dataset ran exactly this checkpoint (``checkpoint_id``), seed, trials
        and bottles in one run, every trial file present. The summary says which stage they came from."""
        from squeezelab.agents.act.checkpoint import CheckpointError, load_checkpoint, resolve
        from squeezelab.episodes import EpisodeError, read_manifest

        try:
            wanted = load_checkpoint(resolve(ckpt)).checkpoint_id
        except (CheckpointError, OSError):
            return None                       # the evaluation itself says what is wrong
        for other in self.stages:
            if other == stage or _split_budget(other)[0] != f"eval_{policy}" or not self.is_done(other):
                continue
            src = self.folder(other)
            try:
                manifest = read_manifest(src)
            except EpisodeError:
                continue
            runs, trials = manifest["runs"], manifest["trials"]
            run = runs[0] if len(runs) == 1 and isinstance(runs[0], dict) else {}
            same = (bool(run) and run.get("checkpoint_id") == wanted and run.get("seed") == seed
                    and run.get("trials") == self.plan.eval_trials and run.get("bottles") == self.plan.eval_bottles
                    and all(isinstance(t, dict) and t.get("file") and (src / str(t["file"])).is_file()
                            for t in trials))
            if not same:
                continue
            shutil.copytree(src, out, copy_function=_link_or_copy)
            self.console.print(f"{stage}: its checkpoint is the one {other} ran (weights {wanted}); "
                               f"reusing {other}'s {len(trials)} trials", highlight=False)
            return {**self.records[other].summary, "reused_from": other}
        return None

    def stage_eval_pi(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._eval("eval_pi", "pi", None, tick)

    def stage_eval_teleop(self, tick: Callable[[float], None]) -> dict[str, Any]:
        return self._eval("eval_teleop", "teleop", None, tick)

    def _generalise(self, stage: str, preset: str, tick: Callable[[float], None]) -> dict[str, Any]:
        """One out-of-distribution bottle: the PI teacher tuned on it, then Π_PI and Π_Teleop (the
        main checkpoints, unchanged) on the rig as tuned (grasp width, P_init); rows in ``rows.json``."""
        from squeezelab.config import with_bottle_preset
        from squeezelab.tune import generalisation

        out = self.folder(stage)
        with lock_output(out, what="reproduce stage"):      # as `generalise --out` there would
            self._fresh(stage)
            cfg = self.cfg.model_copy(deep=True)
            cfg.seed = self.stage_seed(6)                 # the same draws on every preset
            ckpts = {"PI": self.checkpoint("pi"), "Teleop": self.checkpoint("teleop")}
            tick(0.05)
            rows = generalisation(cfg, [preset], ckpts, tuned=True, trials=self.plan.preset_trials, out=out,
                                  device=self.device, console=self.console,
                                  configure=lambda name: with_bottle_preset(cfg, name))
            not_run = [r for r in rows if "not run" in str(r.get("note", ""))]
            if not_run:
                raise StudyError(f"{stage}: {not_run[0]['agent']} {not_run[0]['note']}")
            make_dir(out)
            atomic_write_text(out / "rows.json", json.dumps(rows, indent=1))
        return {r["agent"].replace(" ", "_"): f"{r['sigma_mean']:.0f}±{r['sigma_sd']:.0f} Pa "
                f"{r['on_scale']}/{r['trials']} scale" for r in rows if isinstance(r.get("sigma_mean"), float)}

    # ------------------------------------------------------------------ report
    def stage_report(self, tick: Callable[[float], None]) -> dict[str, Any]:
        from squeezelab.reproduce_report import write_report

        path = write_report(self)
        return {"report": str(path)}


def _link_or_copy(src: str, dst: str) -> str:
    """``shutil.copytree``'s copy function: a finished trial file (never written again) as a hard
    link where the filesystem allows; everything else (the manifest, which a dataset rewrites) a copy."""
    from squeezelab.episodes import EPISODE_GLOB

    if Path(src).match(EPISODE_GLOB):
        try:
            os.link(src, dst)
            return dst
        except OSError:
            pass
    shutil.copy2(src, dst)
    return dst


def _split_budget(stage: str) -> tuple[str, int | None]:
    """``"eval_pi-b1000"`` -> ``("eval_pi", 1000)`` (a budget-curve evaluation, named by
    :meth:`Study.eval_stage`); any other stage -> ``(stage, None)``."""
    m = re.fullmatch(r"(eval_[a-z]+)-b(\d+)", stage)
    if m:
        return m.group(1), int(m.group(2))
    return stage, None


def _dropped(stage: str) -> str | None:
    """The input an ablation stage leaves out (``train_pi-no-image`` -> ``"image"``), else None."""
    m = re.fullmatch(r"(?:train|eval)_pi-no-([a-z]+)", stage)
    return m.group(1) if m else None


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


class SeedStudies:
    """One whole study per seed, in ``DIR/seed-<s>/`` (each resumable on its own), and
    ``DIR/report.md`` over the seeds (:func:`squeezelab.reproduce_report.write_seeds_report`)."""

    def __init__(self, cfg: Config, out: Path, plan: StudyPlan, seeds: list[int], console: Console,
                 quiet: bool = False, device: str = "cpu", lock: OutputLock | None = None) -> None:
        self.cfg = cfg
        self.out = Path(out)
        self.lock = lock
        self.plan = plan
        self.seeds = list(seeds)
        self.console = console
        self.device = device
        self.studies = [Study(cfg, self.out / f"seed-{s}", plan, s, console, quiet=quiet, device=device)
                        for s in self.seeds]

    def run(self) -> Path:
        """Every seed's study (each locking its own folder as it runs), then the report over them,
        holding OUT's lock throughout (taken here unless the caller holds it)."""
        from squeezelab.reproduce_report import write_seeds_report

        own = lock_study(self.out) if self.lock is None or not self.lock.held else None
        try:
            _clean_leftovers(self.out)
            for i, study in enumerate(self.studies):
                self.console.print(f"[bold]seed {study.seed}[/] ({i + 1} of {len(self.studies)}): {study.out}",
                                   highlight=False)
                study.run()
            return write_seeds_report(self)
        finally:
            if own is not None:
                own.release()


def probe_step_s(cfg: Config, device: str, steps: int = 3) -> float:
    """Seconds per training step of the config's ACT at its camera size on ``device``: a few steps on
    random data after one warm-up (for the duration a profile prints before it starts)."""
    from squeezelab.agents.act._torch import torch
    from squeezelab.agents.act.model import ACT, ModelSpec
    from squeezelab.agents.act.runtime import resolve_device
    from squeezelab.training.act import time_optimiser_steps

    a = cfg.agents.act
    dev = resolve_device(device)
    hw = tuple(a.image_size) if a.image_size is not None else (cfg.rig.camera.height, cfg.rig.camera.width)
    spec = ModelSpec.from_config(a, state_dim=13, action_dim=2, image_size=hw)  # type: ignore[arg-type]
    model = ACT(spec).to(dev)
    model.backbone.to(memory_format=torch.channels_last)
    b = a.batch_size
    batch = {"images": torch.randint(0, 255, (b, *hw, 3), dtype=torch.uint8, device=dev),
             "state": torch.randn(b, 13, device=dev), "actions": torch.randn(b, a.chunk_size, 2, device=dev),
             "is_pad": torch.zeros(b, a.chunk_size, dtype=torch.bool, device=dev)}
    return time_optimiser_steps(model, a, batch, dev, steps)


def duration_estimate(study: Study, step_s: float, eval_step_s: float = 0.02) -> float:
    """Seconds the study's unfinished stages should take: two trainings at ``step_s`` a step, the
    evaluations at about 300 policy steps a trial (``eval_step_s`` each, plus the simulation)."""
    total = 0.0
    for stage in study.stages:
        if study.is_done(stage):
            continue
        if stage.startswith("train_"):
            total += (study.ablation_budget if _dropped(stage) else study.train_total) * step_s
        elif stage.startswith("eval_"):
            total += study.plan.eval_trials * 300 * (eval_step_s + 0.003)
        else:
            total += study.estimate_s(stage)
    return total


def format_duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    if seconds < 3 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"
