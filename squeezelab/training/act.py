"""Training ACT on squeezelab trials: one process, or several under ``torchrun`` (DDP).

What one run does:

1. reads the complete trials of the dataset folders (:mod:`squeezelab.training.data`), splits
   them by trial into training and validation (from the seed), computes the
   normalisation statistics on the training trials;
2. builds the model; loads a torchvision ResNet18 file into the backbone if
   one is given, else sets its frozen batch norms from training images;
3. trains with AdamW (transformer at ``lr``, backbone at ``lr_backbone``),
   bf16 autocast where the hardware has native bf16, channels-last images;
4. validates every ``val_every`` steps on a fixed sample of validation
   chunks and keeps ``best.pt`` (lowest validation L1 of the action the agent
   actually executes: zero latent), and ``last.pt`` every ``save_every`` steps
   and at the end (with the optimiser state, step, sampler and RNG state for
   ``--resume``);
5. Ctrl-C (SIGINT), SIGTERM or SIGHUP (a closed terminal) stops at the end of
   the step in progress, saves ``last.pt`` and returns normally; a second
   Ctrl-C aborts at once (the files on disk stay whole: every write is atomic).

Checkpoints always resume:

* **one writer per folder** -- the run holds ``OUT``'s lock
  (:func:`squeezelab.outputs.lock_output`, ``PARENT/.NAME.lock``) from before it looks at
  ``OUT`` to its last write; a second ``train --out OUT`` is refused (exit 2) naming the
  holder.  Under ``torchrun`` rank 0 (the only writer) holds it.
* **no best.pt without a last.pt** -- the first ``best.pt`` of a run is preceded by a
  ``last.pt`` (with the defaults, ``val_every`` 250 < ``save_every`` 500, the first
  best.pt would otherwise come 250 steps before any last.pt, and a run killed between
  them could be neither resumed nor started afresh).
* **--resume from either** -- ``--resume`` continues from ``last.pt``; a folder that
  holds only ``best.pt`` (written by an older version, or its last.pt removed) is
  continued from ``best.pt``'s weights, step and sampler with a fresh optimiser (AdamW's
  moments rebuild within a few hundred steps), and the run says so: a lab user who asks
  to continue a run expects it to continue, not to be told to start over.
* **temporaries cleaned** -- a failed save removes its temporary; the ``.*.pt.*.tmp`` of
  a save that was killed are removed (with a note) when the next run takes the lock.
* **I/O failures in one line** -- a full disk or a read-only folder ends the run with
  :class:`squeezelab.outputs.OutputWriteError` naming the file (exit 1), the previous
  checkpoint under its name untouched.

Under ``torchrun`` (``WORLD_SIZE`` > 1) the process group is initialised
from the environment (gloo on CPU, NCCL on GPUs), the model is wrapped in
``DistributedDataParallel``, each rank draws its own shard of every epoch
(:class:`squeezelab.training.data.ShardedSampler`), and only rank 0 validates and writes files.
The ranks agree every step on whether to stop, so a signal stops all of them
at the same step.
"""

from __future__ import annotations

import math
import os
import signal
import time
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Any, Iterable, Iterator

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from squeezelab import __version__
from squeezelab.agents.act._torch import nn, torch
from squeezelab.agents.act.checkpoint import (
    LAST, BEST, CheckpointError, copy_checkpoint, load_checkpoint, remove_temporaries, save_checkpoint,
)
from squeezelab.clock import utc_timestamp
from squeezelab.training.data import (
    ChunkDataset, DatasetError, Prefetcher, ShardedSampler, compute_stats, scan, split, trained_on,
    validation_indices,
)
from squeezelab.agents.act.model import ACT, ModelSpec, act_loss, count_parameters
from squeezelab.agents.act.resnet import load_pretrained_file
from squeezelab.agents.act.runtime import autocast, resolve_device, resolve_precision
from pydantic import ValidationError

from squeezelab.config import ACTConfig, format_validation_error
from squeezelab.episodes import IMAGE_CAM, QPOS_NAMES
from squeezelab.outputs import OutputBusy, OutputLock, OutputRefused, OutputWriteError, lock_output, make_dir


class TrainError(ValueError):
    """A training run that cannot start (bad resume, bad backbone file); one line."""


def snapshot_dir(out: Path, step: int) -> Path:
    """Where :attr:`TrainOptions.snapshots` keeps the checkpoint of a ``step``-step budget (a folder
    an agent loads like any checkpoint folder)."""
    return Path(out) / f"budget-{step:07d}"


@dataclass
class TrainOptions:
    datasets: list[Path]
    out: Path
    cfg: ACTConfig
    device: str = "cpu"
    resume: bool = False
    steps: int | None = None                 # with resume: a new total; else cfg.steps
    pretrained_backbone: Path | None = None
    quiet: bool = False
    console: Console | None = None
    #: called as progress(step, total) after every step (e.g. by `squeezelab reproduce`'s display)
    progress: Callable[[int, int], None] | None = None
    #: training budgets to keep on the way: at each of these steps the run validates and copies the
    #: best checkpoint so far to ``OUT/budget-<step>/best.pt`` -- what a run of that many steps gives
    #: (the optimiser has no schedule, so the first k steps of a longer run *are* a k-step run)
    snapshots: tuple[int, ...] = ()


@dataclass
class TrainResult:
    step: int
    interrupted: bool
    best_val_l1: float
    best_step: int
    last_loss: float
    samples_per_s: float
    seconds: float
    out: Path
    history: list[dict[str, float]] = field(default_factory=list)
    model: Any = None              # the trained ACT module (unwrapped), on its device


# ---------------------------------------------------------------------------
# Distributed context
# ---------------------------------------------------------------------------


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    initialised: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls, device_kind: str) -> "Dist":
        """Join the process group that ``torchrun`` describes in the environment (if any)."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        import torch.distributed as dist

        rank = int(os.environ["RANK"])
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if not dist.is_initialized():
            backend = "nccl" if device_kind == "cuda" else "gloo"
            if device_kind == "cuda":
                torch.cuda.set_device(local)
            dist.init_process_group(backend=backend)
        return cls(rank=rank, world=world, local_rank=local, initialised=True)

    def any_true(self, flag: bool) -> bool:
        """True on every rank if ``flag`` is true on any (one tiny all-reduce)."""
        if not self.initialised:
            return flag
        import torch.distributed as dist

        t = torch.tensor([1 if flag else 0], dtype=torch.int32)
        if dist.get_backend() == "nccl":
            t = t.cuda()
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())

    def barrier(self) -> None:
        if self.initialised:
            import torch.distributed as dist

            dist.barrier()

    def close(self) -> None:
        if self.initialised:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()


# ---------------------------------------------------------------------------
# Stop on Ctrl-C / SIGTERM / SIGHUP at a step boundary
# ---------------------------------------------------------------------------

#: the signals that stop a training at the end of its step (SIGHUP: the terminal was closed)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class StopFlag:
    """First SIGINT/SIGTERM/SIGHUP sets the flag; a second SIGINT raises KeyboardInterrupt.

    Installed over the command line's own handlers (squeezelab.cli turns SIGTERM and SIGHUP
    into KeyboardInterrupt, which would leave the run without its last.pt) for the training
    loop and the final saves."""

    def __init__(self) -> None:
        self.requested = False
        self.signal_name = ""

    def _handler(self, signum: int, frame: Any) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        self.signal_name = signal.Signals(signum).name

    @contextmanager
    def installed(self) -> Iterator["StopFlag"]:
        import threading

        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        old = {s: signal.signal(s, self._handler) for s in STOP_SIGNALS}
        try:
            yield self
        finally:
            for s, h in old.items():
                signal.signal(s, h)


# ---------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------


def _to(batch: dict[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(v).to(device, non_blocking=True) for k, v in batch.items()}


def make_optimizer(model: ACT, cfg: ACTConfig) -> torch.optim.Optimizer:
    """AdamW with two groups: transformer/heads at ``lr``, backbone at ``lr_backbone`` (0 freezes it)."""
    if cfg.lr_backbone <= 0:
        for p in model.backbone.parameters():
            p.requires_grad_(False)
    groups = [{"params": list(model.head_parameters()), "lr": cfg.lr}]
    backbone = list(model.backbone_parameters())
    if backbone:
        groups.append({"params": backbone, "lr": cfg.lr_backbone})
    try:    # the fused kernel is 2-4x faster on CPU than the per-tensor loop
        return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)


@torch.no_grad()
def clip_gradients(params: list[nn.Parameter], max_norm: float) -> torch.Tensor:
    """``clip_grad_norm_`` without its no-op pass: gradients are scaled only when the norm exceeds ``max_norm``.

    ``clip_grad_norm_`` always multiplies every gradient by
    ``min(1, max_norm / (norm + 1e-6))`` -- a full read and write of 206 MB of
    gradients even when the factor is exactly 1.  Same result, one pass less.
    """
    grads = [p.grad for p in params if p.grad is not None]
    total = nn.utils.get_total_norm(grads)
    if float(total) + 1e-6 > max_norm:
        nn.utils.clip_grads_with_norm_(params, max_norm, total)
    return total


def optimiser_step(net: nn.Module, model: ACT, batch: dict[str, torch.Tensor], optimizer: torch.optim.Optimizer,
                   params: list[nn.Parameter], cfg: ACTConfig, device: torch.device,
                   precision: str) -> dict[str, torch.Tensor]:
    """One training step on ``batch``: forward (``net``: the model or its DDP wrapper) under the
    precision's autocast, the masked L1 + KL loss, backward, clipping, AdamW.  Returns the losses."""
    with autocast(device, precision):
        out = net(batch["images"], batch["state"], batch["actions"], batch["is_pad"])
    losses = act_loss(out, model.normalise_actions(batch["actions"]), batch["is_pad"], cfg.kl_weight)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    if cfg.grad_clip_norm > 0:
        clip_gradients(params, cfg.grad_clip_norm)
    optimizer.step()
    return losses


def time_optimiser_steps(model: ACT, cfg: ACTConfig, batch: dict[str, torch.Tensor], device: torch.device,
                         steps: int = 3) -> float:
    """Median seconds of :func:`optimiser_step` on one batch held in memory (after one warm-up
    step; a fresh optimiser, so ``model``'s weights change): the model's own arithmetic, no loader."""
    optimizer = make_optimizer(model, cfg)
    params = [p for p in model.parameters() if p.requires_grad]
    precision = resolve_precision(cfg.precision, device)
    model.train()
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        optimiser_step(model, model, batch, optimizer, params, cfg, device, precision)
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t0)
    return float(np.median(times))


def off_grid_budgets(budgets: Iterable[int], val_every: int, total: int | None = None) -> list[int]:
    """The budgets whose best checkpoint would not be a shorter run's: a k-step run validates at
    the multiples of ``val_every`` and at k, so a budget (other than the run's own end, ``total``)
    must be on that grid for the validations a longer run makes on the way to be exactly the
    k-step run's."""
    return sorted(k for k in budgets if k % val_every and k != total)


@torch.no_grad()
def validate(model: ACT, ds: ChunkDataset, indices: np.ndarray, batch_size: int, device: torch.device,
             precision: str, kl_weight: float) -> dict[str, float]:
    """Mean validation losses: with the CVAE's posterior mean (l1, kl, loss) and with the
    zero latent the agent uses (``l1_zero``, the number best.pt is chosen on)."""
    was_training = model.training
    model.eval()
    sums = {"loss": 0.0, "l1": 0.0, "kl": 0.0, "l1_zero": 0.0}
    n = 0
    try:
        for i in range(0, len(indices), batch_size):
            b = _to(ds.batch(indices[i:i + batch_size]), device)
            target = model.normalise_actions(b["actions"])
            with autocast(device, precision):
                post = model(b["images"], b["state"], b["actions"], b["is_pad"], sample_latent=False)
                zero = model(b["images"], b["state"])
            lp = act_loss(post, target, b["is_pad"], kl_weight)
            lz = act_loss(zero, target, b["is_pad"], 0.0)
            k = len(b["state"])
            for key in ("loss", "l1", "kl"):
                sums[key] += float(lp[key]) * k
            sums["l1_zero"] += float(lz["l1"]) * k
            n += k
    finally:
        model.train(was_training)
    return {k: v / max(n, 1) for k, v in sums.items()}


def _progress(console: Console, quiet: bool) -> Progress:
    return Progress(
        TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]:.4f}"), TextColumn("val {task.fields[val]}"),
        TextColumn("{task.fields[sps]:.2f} steps/s"), TimeElapsedColumn(), TextColumn("eta"),
        TimeRemainingColumn(), console=console, disable=quiet, transient=False,
    )


def _say(console: Console) -> Callable[..., None]:
    """``console.print`` that a vanished terminal (EIO after a hang-up, EPIPE) cannot stop: the
    training goes on to its step boundary and saves last.pt whatever happened to its output."""

    def say(*args: Any, **kw: Any) -> None:
        with suppress(OSError):
            console.print(*args, **kw)

    return say


@contextmanager
def _shown(progress: Progress) -> Iterator[Progress]:
    """The progress display for the loop; a terminal that is gone when it starts or stops (a
    closed window) is not an error of the training's."""
    with suppress(OSError):
        progress.start()
    try:
        yield progress
    finally:
        with suppress(OSError):
            progress.stop()


def train(opts: TrainOptions) -> TrainResult:
    """Run (or resume) one training; see the module docstring."""
    console = opts.console or Console(stderr=True)
    device = resolve_device(opts.device)
    dist = Dist.from_env(device.type)
    # Subnormal floats (below 1.2e-38: Adam's second moments of tiny gradients) take a slow path in
    # the CPU's arithmetic; flushing them to zero makes a step ~8 % faster on a 2-core AVX2 CPU
    # (96x128) and changes nothing a float32 model can represent above that.
    flushed = device.type == "cpu" and torch.set_flush_denormal(True)
    lock = None
    try:
        lock = _lock_out(Path(opts.out), dist)
        return _train(opts, console, device, dist)
    finally:
        if lock is not None:
            lock.release()
        if flushed:
            torch.set_flush_denormal(False)
        dist.close()


def _lock_out(out: Path, dist: Dist) -> OutputLock | None:
    """Rank 0 (the only writer) locks ``out`` for the whole run; every rank learns whether it could,
    so a refused lock stops all of them instead of leaving the others waiting in a collective."""
    lock = None
    error: Exception | None = None
    if dist.main:
        try:
            lock = lock_output(out.resolve(), what="training")
        except (OutputBusy, OutputRefused, OutputWriteError) as e:
            error = e
    if dist.any_true(error is not None):
        if error is not None:
            raise error
        raise TrainError(f"{out}: rank 0 could not lock the checkpoint folder (see its message)")
    return lock


def _train(opts: TrainOptions, console: Console, device: torch.device, dist: Dist) -> TrainResult:
    if device.type == "cuda" and dist.initialised:
        device = torch.device("cuda", dist.local_rank)
    out = Path(opts.out)
    say = _say(console) if dist.main else (lambda *a, **k: None)

    # -- under the lock: what a killed save left is removed ------------------------------
    if out.exists() and not out.is_dir():
        raise OutputRefused(f"--out {out} is a file; give a checkpoint folder")
    if dist.main:
        for folder in [out, *sorted(out.glob("budget-*"))]:
            for note in remove_temporaries(folder):
                say(f"[yellow]note:[/] {note}", highlight=False)
    dist.barrier()

    # -- resume: the run's config and state come from last.pt (or best.pt) --------------
    ckpt = None
    cfg = opts.cfg
    if opts.resume:
        last = out / LAST
        source = last if last.is_file() else out / BEST
        if not source.is_file():
            raise TrainError(f"--resume: no {LAST} (nor {BEST}) in {out}: nothing to continue")
        try:
            ckpt = load_checkpoint(source)
        except CheckpointError as e:
            hint = (f"; move it aside to continue from {BEST}" if source == last and (out / BEST).is_file()
                    else "")
            raise TrainError(f"--resume: {e}{hint}") from None
        if "sampler" not in ckpt.meta:
            raise TrainError(f"--resume: {source} holds no sampler state (not written by `squeezelab train`)")
        if ckpt.optimizer is None:
            if source == last:
                raise TrainError(f"--resume: {last} holds no optimiser state")
            say(f"[yellow]note:[/] {out} has no {LAST}: continuing from {BEST} (step {ckpt.meta['step']}) "
                "with a fresh optimiser", highlight=False)
        try:
            cfg = ACTConfig.model_validate(ckpt.meta["config"])
        except ValidationError as e:
            raise TrainError(f"--resume: {source}: its saved config is no longer valid "
                             f"({format_validation_error(e, 'checkpoint', ACTConfig, prefix='agents.act')})") from None
    elif (out / LAST).exists() or (out / BEST).exists():
        raise TrainError(f"{out} already holds checkpoints: --resume to continue that run, or choose another --out")
    total_steps = opts.steps if opts.steps is not None else cfg.steps
    precision = resolve_precision(cfg.precision, device)

    # -- data --------------------------------------------------------------------------
    trials, infos = scan(opts.datasets)
    ids = [i.dataset_id for i in infos]
    if ckpt is not None and ckpt.meta.get("dataset_ids") != ids:
        raise TrainError(f"--resume: {ckpt.path} was trained on datasets {ckpt.meta.get('dataset_ids')}, "
                         f"these are {ids}")
    rates = {t.rate_hz for t in trials}
    if len(rates) > 1:
        raise DatasetError(f"trials were recorded at different control rates: {sorted(rates)} Hz")
    train_trials, val_trials = split(trials, cfg.val_fraction, cfg.seed)
    camera_hw = trials[0].image_hw
    image_size = tuple(cfg.image_size) if cfg.image_size is not None else camera_hw
    stats = compute_stats(train_trials, cfg.std_floor)
    budget = cfg.cache_images_mb
    train_ds = ChunkDataset(train_trials, cfg.chunk_size, image_size, cache_mb=budget)
    val_ds = ChunkDataset(val_trials, cfg.chunk_size, image_size, cache_mb=budget) if val_trials else None
    val_idx = validation_indices(len(val_ds), cfg.val_batches * cfg.batch_size, cfg.seed) if val_ds else None

    # -- model -------------------------------------------------------------------------
    torch.manual_seed(cfg.seed)
    spec = ModelSpec.from_config(cfg, state_dim=len(QPOS_NAMES), action_dim=train_trials[0].actions.shape[1],
                                 image_size=image_size)  # type: ignore[arg-type]
    model = ACT(spec)
    calibrated = False
    pretrained = None
    if ckpt is not None:
        model.load_state_dict(ckpt.weights, strict=True)
        calibrated = bool(ckpt.meta.get("backbone_calibrated"))
        pretrained = ckpt.meta.get("pretrained_backbone")
    else:
        if opts.pretrained_backbone is not None:
            try:
                load_pretrained_file(model.backbone, opts.pretrained_backbone)
            except ValueError as e:
                raise TrainError(f"--pretrained-backbone: {e}") from None
            pretrained = str(Path(opts.pretrained_backbone).resolve())
        elif cfg.calibrate_backbone:
            rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xB9]))
            pick = rng.choice(len(train_ds), size=min(64, len(train_ds)), replace=False)
            model.calibrate_backbone(torch.from_numpy(train_ds.batch(pick)["images"]))
            calibrated = True
        model.set_stats(stats)
    model.to(device)
    model.backbone.to(memory_format=torch.channels_last)
    optimizer = make_optimizer(model, cfg)
    params = [p for p in model.parameters() if p.requires_grad]
    step = 0
    best_l1 = math.inf
    best_step = -1
    history: list[dict[str, float]] = []
    sampler = ShardedSampler(len(train_ds), cfg.batch_size, cfg.seed, dist.rank, dist.world)
    if ckpt is not None:
        if ckpt.optimizer is not None:          # None: best.pt alone, a fresh optimiser (see above)
            optimizer.load_state_dict(ckpt.optimizer)
        step = int(ckpt.meta["step"])
        best_l1 = float(ckpt.meta.get("best_val_l1") if ckpt.meta.get("best_val_l1") is not None else math.inf)
        best_step = int(ckpt.meta.get("best_step", -1))
        history = list(ckpt.meta.get("history", []))
        sampler.load_state(ckpt.meta["sampler"])
        if dist.rank == 0 and isinstance(ckpt.rng.get("torch"), torch.Tensor):
            torch.set_rng_state(ckpt.rng["torch"])
        else:
            torch.manual_seed(hash((cfg.seed, step, dist.rank)) % 2**62)
    else:
        torch.manual_seed(cfg.seed * 1009 + dist.rank)    # dropout / latent noise differ per rank
    net: nn.Module = model
    if dist.initialised:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    base_meta: dict[str, Any] = {
        "software_version": __version__, "torch_version": torch.__version__,
        "config": cfg.model_dump(mode="json"), "model_spec": spec.to_dict(), "stats": stats,
        "observation": {"camera": IMAGE_CAM, "image_height": camera_hw[0], "image_width": camera_hw[1],
                        "model_image_size": list(image_size), "state_names": list(QPOS_NAMES),
                        "action": "relative gripper move (mm)", "rate_hz": rates.pop()},
        "datasets": [{"path": str(i.folder.resolve()), "dataset_id": i.dataset_id, "files": i.files,
                      "used": i.used, "skipped": i.skipped} for i in infos],
        "dataset_ids": ids, "trained_on": trained_on(trials),
        "train_trials": [str(t.path) for t in train_trials], "val_trials": [str(t.path) for t in val_trials],
        "precision": precision, "device": device.type, "world_size": dist.world,
        "pretrained_backbone": pretrained, "backbone_calibrated": calibrated,
        "parameters": count_parameters(model),
    }

    def meta_now(kind: str, loss: float) -> dict[str, Any]:
        return {**base_meta, "kind": kind, "step": step, "steps": total_steps, "train_loss": loss,
                "best_val_l1": None if not math.isfinite(best_l1) else best_l1, "best_step": best_step,
                "history": history[-200:], "sampler": loader.state if loader is not None else sampler.state(),
                "created": utc_timestamp()}

    saved_at = -1

    def save_last(loss: float) -> None:
        nonlocal saved_at
        saved_at = step
        if dist.main:
            rng = {"torch": torch.get_rng_state()}
            save_checkpoint(out / LAST, model.state_dict(), meta_now("last", loss),
                            optimizer=optimizer.state_dict(), rng=rng)

    best_written = ckpt is not None and (out / BEST).is_file()

    def save_best(loss: float) -> None:
        nonlocal best_written
        if dist.main and saved_at != step and not (out / LAST).is_file():
            save_last(loss)                 # never a best.pt without a last.pt to resume from
        best_written = True
        if dist.main:
            save_checkpoint(out / BEST, model.state_dict(), meta_now("best", loss))

    snapshots = set(opts.snapshots)

    def save_snapshot(loss: float) -> None:
        """The budget's checkpoint: the best so far (the weights now when there is no validation)."""
        folder = snapshot_dir(out, step)
        if val_ds is None or not best_written:
            save_checkpoint(folder / BEST, model.state_dict(), {**meta_now("best", loss), "budget_steps": step})
            return
        copy_checkpoint(out / BEST, folder / BEST)

    bad = sorted(k for k in snapshots if k < 1 or k > total_steps)
    if bad:
        raise TrainError(f"budget(s) {bad} outside 1..{total_steps} steps")
    off_grid = off_grid_budgets(snapshots, cfg.val_every, total_steps)
    if off_grid:
        raise TrainError(f"budget(s) {off_grid} are not multiples of val_every ({cfg.val_every})")
    missed = sorted(k for k in snapshots if k < step and not (snapshot_dir(out, k) / BEST).is_file())
    if missed:
        raise TrainError(f"budget(s) {missed}: {out} is already at step {step} without them; "
                         "train those budgets in a fresh --out")

    if dist.main:
        make_dir(out)
        n_reg = sum(t.steps for t in trials)
        skipped = sum(sum(i.skipped.values()) for i in infos)
        say(f"ACT: {len(train_trials)} training / {len(val_trials)} validation trials "
            f"({n_reg} regulation steps; {skipped} trial(s) skipped), trained on {base_meta['trained_on']!r}; "
            f"images {camera_hw[0]}x{camera_hw[1]} -> {image_size[0]}x{image_size[1]}; "
            f"{count_parameters(model) / 1e6:.1f} M parameters; {device.type} {precision}"
            + (f" x{dist.world} ranks" if dist.world > 1 else "")
            + ("; backbone " + ("ImageNet weights" if pretrained else "from scratch (frozen BN calibrated)"
                                if calibrated else "from scratch")), highlight=False)
        if not val_trials:
            say("[yellow]only one trial: no validation; best.pt is the last step's weights[/]")
        if step >= total_steps:
            say(f"already at step {step} of {total_steps}: nothing to train (give a larger --steps)")

    # batches are assembled in a background thread while the step computes (sampler state per batch)
    loader = Prefetcher(train_ds, sampler, depth=2, convert=lambda b: _to(b, device)) if step < total_steps else None
    if dist.main and step in snapshots and not (snapshot_dir(out, step) / BEST).is_file():
        # resumed exactly at a budget that an earlier run (without that budget) ended on
        save_snapshot(float(ckpt.meta.get("train_loss", math.nan)) if ckpt is not None else math.nan)
    stop = StopFlag()
    loss_value = float("nan")
    interrupted = False
    t_start = time.perf_counter()
    start_step = step
    model.train()
    progress = _progress(console, opts.quiet or not dist.main)
    # the handlers stay until the final saves are written: a signal then only sets the flag again
    with stop.installed():
        try:
            with _shown(progress):
                task = progress.add_task("train", total=total_steps, completed=step, loss=float("nan"), val="-",
                                         sps=0.0)
                while step < total_steps:
                    if dist.any_true(stop.requested):
                        interrupted = True
                        break
                    losses = optimiser_step(net, model, loader.next(), optimizer, params, cfg, device, precision)
                    step += 1
                    loss_value = float(losses["loss"].detach())
                    if not math.isfinite(loss_value):
                        # The weights are now non-finite too: they are not saved over last.pt (a
                        # resume would only train into the same NaN); the checkpoints on disk are
                        # those of the last finite step that saved.
                        kept = (f"{LAST} is from step {saved_at}" if saved_at >= 0 else
                                f"{LAST} is the one resumed from" if ckpt is not None and (out / LAST).is_file()
                                else f"no {LAST} was written")
                        raise TrainError(f"loss is {loss_value} at step {step}; not saved ({kept}); "
                                         "lower lr or check the data, and train into a new --out")
                    sps = (step - start_step) / max(time.perf_counter() - t_start, 1e-9)
                    progress.update(task, completed=step, loss=loss_value, sps=sps)
                    if opts.progress is not None and dist.main:
                        opts.progress(step, total_steps)
                    last_step = step == total_steps
                    snap = step in snapshots            # a multiple of val_every: validated below
                    if dist.main and (step % cfg.val_every == 0 or last_step):
                        entry = {"step": float(step), "loss": loss_value, "l1": float(losses["l1"].detach()),
                                 "kl": float(losses["kl"].detach())}
                        if val_ds is not None:
                            v = validate(model, val_ds, val_idx, cfg.batch_size, device, precision, cfg.kl_weight)
                            entry.update({f"val_{k}": x for k, x in v.items()})
                            improved = v["l1_zero"] < best_l1
                            if improved:
                                best_l1, best_step = v["l1_zero"], step
                            history.append(entry)
                            progress.update(task, val=f"{v['l1_zero']:.4f}" + (" *" if improved else ""))
                            msg = (f"step {step}/{total_steps}  loss {loss_value:.4f}  val l1 {v['l1_zero']:.4f}"
                                   f"{' (best)' if improved else ''}  {sps:.2f} steps/s")
                            if opts.quiet:
                                say(msg, highlight=False)
                            if improved:
                                save_best(loss_value)
                        else:
                            history.append(entry)
                    if dist.main and (step % cfg.save_every == 0 or last_step) and saved_at != step:
                        save_last(loss_value)
                    if dist.main and snap:
                        save_snapshot(loss_value)
                seconds = time.perf_counter() - t_start
        finally:
            if loader is not None:
                loader.close()
        if dist.main:
            if saved_at != step:
                save_last(loss_value)
            if val_ds is None or not best_written:     # no validation (yet): the final weights
                save_best(loss_value)
            if interrupted:
                say(f"[yellow]{stop.signal_name or 'stop'}: stopped at step {step}; saved {out / LAST} "
                    f"(continue with --resume)[/]", highlight=False)
    dist.barrier()
    sps = (step - start_step) / max(seconds, 1e-9)
    return TrainResult(step=step, interrupted=interrupted, best_val_l1=best_l1, best_step=best_step,
                       last_loss=loss_value, samples_per_s=sps * cfg.batch_size * dist.world, seconds=seconds,
                       out=out, history=history, model=model)
