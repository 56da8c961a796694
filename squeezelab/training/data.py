"""Training data for ACT: trials read through :mod:`squeezelab.episodes`, cut into chunks.

* Only *complete* trials with a gripper and a camera are used; each is read
  once, and only its regulation steps (``/time >= 0``, ``PHASE_REGULATE``)
  are kept -- the protocol's squeeze to P_init is not the agent's behaviour.
* A sample is one regulation step ``t``: the image and state at ``t`` and the
  actions ``t .. t + chunk - 1``, zero-padded past the end of the trial with
  ``is_pad`` marking the padding (the loss ignores it).
* The split into training and validation is by trial, from the seed.
* Normalisation statistics are the mean and std over every regulation step
  of the training trials, concatenated (trials of any length -- no stacking
  of equal-length episodes as the original ACT's loader needs).
* Batches are assembled in a background thread while the previous step
  computes (:class:`Prefetcher`).
* Images: when they fit in ``cache_images_mb``, each trial's regulation
  images are read into memory once, in one sequential read (about 0.2 ms a
  frame at 72x96; a batch then costs a copy); otherwise they are read per
  sample from the open HDF5 file (one frame per chunk, so one chunk
  decompressed per image).  Images are resized to the model's input size
  once, when loaded.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from squeezelab.episodes import (
    IMAGES, PHASE_REGULATE, QPOS_NAMES, STATE_DIM, EpisodeError, dataset_id, list_episodes,
    open_episode, read_episode,
)


class DatasetError(ValueError):
    """No usable training data; the message is one line naming the folder(s) and the reason."""


@dataclass
class Trial:
    """One trial's regulation steps."""

    path: Path
    agent: str
    state: np.ndarray                 # (T, 13) float32
    actions: np.ndarray               # (T, A) float32
    start: int                        # index of the first regulation step in the file
    image_hw: tuple[int, int]         # the camera's size in the file
    rate_hz: float | None = None      # the control rate it was recorded at
    images: np.ndarray | None = None  # (T, h, w, 3) uint8 at the model's size, when cached

    @property
    def steps(self) -> int:
        return int(self.state.shape[0])


@dataclass
class DatasetInfo:
    folder: Path
    dataset_id: str
    files: int
    used: int
    skipped: dict[str, int] = field(default_factory=dict)


def regulation_slice(time: np.ndarray, phase: np.ndarray | None) -> slice | None:
    """The contiguous tail of regulation steps, or None when there are none.

    Regulation follows the squeeze to P_init in every trial, so the mask is a
    tail; a file where it is not is refused (it was not written by the protocol).
    """
    mask = time >= 0.0
    if phase is not None and phase.shape == time.shape:
        mask &= phase == PHASE_REGULATE
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return None
    start = int(idx[0])
    if not mask[start:].all():
        raise EpisodeError("regulation steps are not one contiguous run")
    return slice(start, len(time))


def scan(folders: Sequence[str | Path]) -> tuple[list[Trial], list[DatasetInfo]]:
    """Read the state and actions of every usable trial in ``folders`` (images later).

    Raises :class:`DatasetError` when a folder is missing or holds no trial
    files, when no complete trial with images is found, or when trials
    disagree on the image size or the state layout.
    """
    if not folders:
        raise DatasetError("no dataset folder given")
    trials: list[Trial] = []
    infos: list[DatasetInfo] = []
    for folder in folders:
        folder = Path(folder)
        if not folder.is_dir():
            raise DatasetError(f"{folder}: no such dataset folder")
        files = list_episodes(folder)
        if not files:
            raise DatasetError(f"{folder}: no trial files (episode_*.hdf5)")
        skipped: Counter[str] = Counter()
        used = 0
        for path in files:
            try:
                trial, why = _read_trial(path)
            except EpisodeError as e:
                raise DatasetError(str(e)) from None
            if trial is None:
                skipped[why] += 1
                continue
            trials.append(trial)
            used += 1
        infos.append(DatasetInfo(folder, dataset_id(folder), len(files), used, dict(skipped)))
    if not trials:
        reasons = Counter()
        for i in infos:
            reasons.update(i.skipped)
        why = ", ".join(f"{n} {r}" for r, n in reasons.most_common())
        raise DatasetError(f"no complete trials with images in {', '.join(str(i.folder) for i in infos)} ({why})")
    sizes = {t.image_hw for t in trials}
    if len(sizes) > 1:
        raise DatasetError("trials have different image sizes: "
                           + ", ".join(f"{h}x{w}" for h, w in sorted(sizes)) + " (train on one camera setting)")
    return trials, infos


def _read_trial(path: Path) -> tuple[Trial | None, str]:
    """One trial's regulation state and actions, or (None, reason it is skipped)."""
    with open_episode(path) as f:
        attrs = {k: f.attrs[k] for k in ("complete", "qpos_names", "rate_hz") if k in f.attrs}
        has_images = IMAGES in f
        image_hw = tuple(int(v) for v in f[IMAGES].shape[1:3]) if has_images else (0, 0)
    if not bool(attrs.get("complete", False)):
        return None, "incomplete"
    names = attrs.get("qpos_names")
    if names is not None:
        names = json.loads(names.decode() if isinstance(names, bytes) else str(names))
        if tuple(names) != QPOS_NAMES:
            raise EpisodeError(f"{path}: state layout {names} is not this version's {list(QPOS_NAMES)}")
    if not has_images:
        return None, "without images"
    ep = read_episode(path, images=False, gripper=True)
    if ep.qpos is None or ep.action is None:
        return None, "without gripper"
    try:
        sl = regulation_slice(ep.time, ep.phase)
    except EpisodeError as e:
        raise EpisodeError(f"{path}: {e}") from None
    if sl is None:
        return None, "without regulation steps"
    state = ep.qpos[sl]
    actions = ep.action[sl]
    if not (np.isfinite(state).all() and np.isfinite(actions).all()):
        return None, "with non-finite state or actions"
    return Trial(path=path, agent=ep.agent, state=np.ascontiguousarray(state), actions=np.ascontiguousarray(actions),
                 start=sl.start, image_hw=image_hw,  # type: ignore[arg-type]
                 rate_hz=float(attrs["rate_hz"]) if "rate_hz" in attrs else None), ""


def split(trials: Sequence[Trial], val_fraction: float, seed: int) -> tuple[list[Trial], list[Trial]]:
    """Deterministic train/validation split by trial (a permutation from ``seed``).

    At least one trial is held out when there are two or more and
    ``val_fraction`` > 0; a single trial is all training (no validation).
    """
    n = len(trials)
    n_val = 0 if n < 2 or val_fraction <= 0 else min(n - 1, max(1, round(val_fraction * n)))
    order = np.random.default_rng(np.random.SeedSequence([seed, 0xAC7])).permutation(n)
    val_idx = set(order[:n_val].tolist())
    train = [t for i, t in enumerate(trials) if i not in val_idx]
    val = [t for i, t in enumerate(trials) if i in val_idx]
    return train, val


def compute_stats(trials: Iterable[Trial], std_floor: float) -> dict[str, list[float]]:
    """Mean and std (clipped below at ``std_floor``) of state and action over all steps of ``trials``."""
    trials = list(trials)
    state = np.concatenate([t.state for t in trials]).astype(np.float64)
    actions = np.concatenate([t.actions for t in trials]).astype(np.float64)
    return {
        "state_mean": state.mean(0).tolist(),
        "state_std": np.maximum(state.std(0), std_floor).tolist(),
        "action_mean": actions.mean(0).tolist(),
        "action_std": np.maximum(actions.std(0), std_floor).tolist(),
        "steps": int(len(state)),
    }


def trained_on(trials: Iterable[Trial]) -> str:
    """The agent that made the training data ("pi", "teleop"), or "a+b" for a mix."""
    return "+".join(sorted({t.agent for t in trials}))


def resize_uint8(images: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize (N, H, W, 3) uint8 images to ``size`` (bilinear, antialiased), in batches."""
    if images.shape[1:3] == tuple(size):
        return images
    from squeezelab.agents.act._torch import F, torch

    out = np.empty((len(images), size[0], size[1], 3), np.uint8)
    for i in range(0, len(images), 64):
        x = torch.from_numpy(images[i:i + 64]).permute(0, 3, 1, 2).float()
        y = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
        out[i:i + 64] = y.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return out


class ChunkDataset:
    """Samples (image, state, action chunk, is_pad) from regulation steps of some trials."""

    def __init__(self, trials: Sequence[Trial], chunk_size: int, image_size: tuple[int, int],
                 cache_mb: float = math.inf) -> None:
        self.trials = list(trials)
        self.chunk = chunk_size
        self.image_size = tuple(image_size)
        lengths = np.array([t.steps for t in self.trials], dtype=np.int64)
        self.offsets = np.concatenate(([0], np.cumsum(lengths)))
        h, w = self.image_size
        self.cached = len(self) * h * w * 3 <= cache_mb * 2**20
        self._files: dict[int, Any] = {}
        if self.cached:
            for t in self.trials:
                if t.images is None:
                    t.images = self._read_images(t)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _read_images(self, t: Trial) -> np.ndarray:
        with open_episode(t.path) as f:
            imgs = f[IMAGES][t.start:t.start + t.steps]
        if imgs.shape[0] != t.steps:
            raise DatasetError(f"{t.path}: /{IMAGES} has {imgs.shape[0] + t.start} frames for "
                               f"{t.start + t.steps} steps")
        return resize_uint8(imgs, self.image_size)

    def locate(self, index: int) -> tuple[int, int]:
        """Sample index -> (trial number, step within its regulation)."""
        ti = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return ti, int(index - self.offsets[ti])

    def _image(self, ti: int, step: int) -> np.ndarray:
        t = self.trials[ti]
        if t.images is not None:
            return t.images[step]
        f = self._files.get(ti)
        if f is None:
            f = self._files[ti] = open_episode(t.path)
        return resize_uint8(f[IMAGES][t.start + step][None], self.image_size)[0]

    def batch(self, indices: Sequence[int]) -> dict[str, np.ndarray]:
        """Numpy arrays: images (B, h, w, 3) uint8, state (B, S), actions (B, C, A), is_pad (B, C) bool."""
        b = len(indices)
        a_dim = self.trials[0].actions.shape[1]
        h, w = self.image_size
        images = np.empty((b, h, w, 3), np.uint8)
        state = np.empty((b, STATE_DIM), np.float32)
        actions = np.zeros((b, self.chunk, a_dim), np.float32)
        is_pad = np.ones((b, self.chunk), bool)
        for i, index in enumerate(indices):
            ti, step = self.locate(int(index))
            t = self.trials[ti]
            images[i] = self._image(ti, step)
            state[i] = t.state[step]
            n = min(self.chunk, t.steps - step)
            actions[i, :n] = t.actions[step:step + n]
            is_pad[i, :n] = False
        return {"images": images, "state": state, "actions": actions, "is_pad": is_pad}

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()


class ShardedSampler:
    """An endless stream of batches of sample indices, sharded across DDP ranks.

    Epoch ``e`` is a permutation of all indices drawn from ``(seed, e)``; rank
    ``r`` of ``world`` takes every ``world``-th index from position ``r``
    (truncated so every rank has as many) -- DistributedSampler's scheme.
    The state is two integers (epoch, position), saved in checkpoints so a
    resumed run sees the same batches it would have.
    """

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world: int = 1) -> None:
        if n < 1:
            raise DatasetError("no training samples")
        self.n, self.batch_size, self.seed, self.rank, self.world = n, batch_size, seed, rank, world
        self.epoch = 0
        self.pos = 0
        self._shard = self._make_shard()

    def _make_shard(self) -> np.ndarray:
        perm = np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, 0x5A])).permutation(self.n)
        per_rank = max(1, self.n // self.world)
        if self.n < self.world:                     # fewer samples than ranks: repeat
            perm = np.resize(perm, self.world)
        return perm[self.rank::self.world][:per_rank]

    def state(self) -> dict[str, int]:
        return {"epoch": self.epoch, "pos": self.pos}

    def load_state(self, s: dict[str, int]) -> None:
        self.epoch, self.pos = int(s["epoch"]), int(s["pos"])
        self._shard = self._make_shard()

    def next_batch(self) -> np.ndarray:
        out: list[int] = []
        while len(out) < self.batch_size:
            if self.pos >= len(self._shard):
                self.epoch += 1
                self.pos = 0
                self._shard = self._make_shard()
            take = self._shard[self.pos:self.pos + self.batch_size - len(out)]
            out.extend(take.tolist())
            self.pos += len(take)
        return np.asarray(out, dtype=np.int64)


class Prefetcher:
    """Batches assembled ahead of the training step in a background thread (loading overlaps compute).

    The thread draws index batches from ``sampler`` and assembles them with
    ``dataset.batch`` (then ``convert``, e.g. to tensors) up to ``depth``
    batches ahead; :meth:`next` hands them over in order, each with the
    sampler state *after* it, so a checkpoint saves the position of the last
    batch actually trained on (not of the ones waiting) and ``--resume`` sees
    exactly the batches an uninterrupted run would.  The step releases the
    GIL inside torch, and a batch is mostly memory copies, so one thread is
    enough; an exception in the thread is raised by :meth:`next`.
    """

    _END = object()

    def __init__(self, dataset: "ChunkDataset", sampler: "ShardedSampler", depth: int = 2,
                 convert: Any = None) -> None:
        import queue
        import threading

        self.dataset, self.sampler = dataset, sampler
        self.convert = convert or (lambda b: b)
        self._q: "queue.Queue[Any]" = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self.state = sampler.state()
        self._thread = threading.Thread(target=self._run, name="act-loader", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                idx = self.sampler.next_batch()
                item = (self.convert(self.dataset.batch(idx)), self.sampler.state())
                while not self._stop.is_set():
                    try:
                        self._q.put(item, timeout=0.1)
                        break
                    except Exception:  # queue.Full
                        continue
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            self._q.put((self._END, e))

    def next(self) -> Any:
        batch, state = self._q.get()
        if batch is self._END:
            raise state
        self.state = state
        return batch

    def close(self) -> None:
        self._stop.set()
        try:
            while True:
                self._q.get_nowait()
        except Exception:  # queue.Empty
            pass
        self._thread.join(timeout=5)


def validation_indices(n: int, count: int, seed: int) -> np.ndarray:
    """A fixed sample of validation indices (the same at every validation, so losses compare)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7A1]))
    if count >= n:
        return np.arange(n)
    return np.sort(rng.choice(n, size=count, replace=False))
