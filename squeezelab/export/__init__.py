"""Getting squeezelab trials out to other tools, and folders of trials together.

* :mod:`squeezelab.export.lerobot` -- a LeRobot v3.0 dataset (pyarrow + PyAV, extra ``[export]``);
* :mod:`squeezelab.export.act` -- files the original ACT loader (tonyzhaozh/act ``utils.py``) reads;
* :mod:`squeezelab.export.merge` -- one squeezelab dataset from several folders or rigs.

All of them read trials through :mod:`squeezelab.episodes` and write their output
through :func:`output_folder` (:func:`squeezelab.outputs.publish_folder`): OUT is locked
for the whole run (a second export into it is refused, exit 2), written into a hidden
temporary folder beside it and published at the end without replacing anything; an
existing OUT is replaced only with ``--overwrite``, never while a ``collect`` holds its
``DIR/.lock``, and never when it is one of the inputs (or inside or around one).  A
failed run (a full disk, a read-only folder) is one line naming the path, and leaves
nothing under OUT and no temporary behind.

A trial file that is not consistent (per-step datasets of different lengths, a missing
``/observations/pressure``, a ``/time`` that is not numbers) is left out BY NAME with a
line, like an incomplete trial: the rest of the dataset stays usable (docs/export.md).
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import h5py
import numpy as np

from squeezelab import episodes as _episodes
from squeezelab.episodes import (
    ACTION, AGE, AGENT_ACTION, COMMAND_WIDTH, IMAGES, PHASE, PRESSURE, QPOS, STATE_DIM, TIME, TIMING_ACTUAL,
    TIMING_COMPUTE, TIMING_SCHEDULED, TIMING_TICK, TRIGGER, EpisodeError, episode_index, list_episodes,
    open_episode, read_attrs,
)
from squeezelab.outputs import OutputRefused, OutputWriteError, publish_folder, write_error


class ExportError(ValueError):
    """Bad input for an export or a merge (exit code 2): one line, naming what is wrong."""


#: Datasets with one row per control step: in a consistent file each has as many rows as /time.
STEP_DATASETS = (TIME, PHASE, QPOS, IMAGES, PRESSURE, TRIGGER, AGE, ACTION, AGENT_ACTION, COMMAND_WIDTH,
                 TIMING_TICK, TIMING_SCHEDULED, TIMING_ACTUAL, TIMING_COMPUTE)


@dataclass
class TrialRef:
    """One trial file picked for an export or a merge, with what is needed to choose and check it."""

    path: Path
    folder: Path
    attrs: dict[str, Any]
    steps: int
    image_shape: tuple[int, int] | None
    has_gripper: bool
    has_trigger: bool
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return bool(self.attrs.get("complete", False))

    @property
    def index(self) -> int | None:
        return episode_index(self.path)

    @property
    def rate_hz(self) -> float:
        return float(self.attrs.get("rate_hz", 15.0))

    @property
    def schema_version(self) -> Any:
        return self.attrs.get("schema_version")

    def config(self) -> dict[str, Any]:
        try:
            return json.loads(self.attrs.get("config", "{}"))
        except (TypeError, json.JSONDecodeError):
            return {}

    @property
    def rig(self) -> str | None:
        rig = self.config().get("rig", {})
        return rig.get("name") if isinstance(rig, dict) else None


def _consistent(f: h5py.File, path: Path) -> int:
    """The number of steps of an open trial file, or EpisodeError naming what is inconsistent.

    The reader's own check (:func:`squeezelab.episodes.check_trial_file`) comes first; these
    shape and type checks of what an export reads follow it (they read no data)."""
    _episodes.check_trial_file(f, path)
    for name in (TIME, PRESSURE):
        obj = f.get(name)
        if obj is None:
            raise EpisodeError(f"{path}: missing /{name}")
        if not isinstance(obj, h5py.Dataset):
            raise EpisodeError(f"{path}: /{name} is not a dataset")
    t = f[TIME]
    if t.ndim != 1:
        raise EpisodeError(f"{path}: /{TIME} has shape {t.shape}, not one value per step")
    if t.dtype.kind not in "fiu":
        raise EpisodeError(f"{path}: /{TIME} holds {t.dtype} values, not numbers")
    steps = int(t.shape[0])
    for name in STEP_DATASETS:
        obj = f.get(name)
        if obj is None:
            continue
        if not isinstance(obj, h5py.Dataset):
            raise EpisodeError(f"{path}: /{name} is not a dataset")
        if obj.ndim == 0 or obj.shape[0] != steps:
            raise EpisodeError(f"{path}: /{name} has shape {obj.shape} for {steps} steps")
        if obj.dtype.kind not in "fiub":
            raise EpisodeError(f"{path}: /{name} holds {obj.dtype} values, not numbers")
    if QPOS in f and f[QPOS].shape[1:] != (STATE_DIM,):
        raise EpisodeError(f"{path}: /{QPOS} has shape {f[QPOS].shape}, not ({steps}, {STATE_DIM})")
    if ACTION in f and f[ACTION].shape[1:] != (1,):
        raise EpisodeError(f"{path}: /{ACTION} has shape {f[ACTION].shape}, not ({steps}, 1)")
    return steps


def probe(path: Path, folder: Path | None = None) -> TrialRef:
    """Read a trial's attributes and shapes (not its data); EpisodeError for a file that is
    unreadable or inconsistent."""
    f = open_episode(path)
    try:
        attrs = read_attrs(f)
        for name in ("agent", "complete", "schema_version"):
            if name not in attrs:
                raise EpisodeError(f"{path}: missing attribute {name}")
        steps = _consistent(f, Path(path))
        shape = None
        if IMAGES in f:
            ds = f[IMAGES]
            if ds.ndim != 4 or ds.shape[3] != 3 or ds.dtype != np.uint8:
                raise EpisodeError(f"{path}: /{IMAGES} has shape {ds.shape} ({ds.dtype}), not (steps, H, W, 3) uint8")
            shape = (int(ds.shape[1]), int(ds.shape[2]))
        has_gripper = QPOS in f and ACTION in f
        return TrialRef(path=Path(path), folder=Path(folder) if folder else Path(path).parent, attrs=attrs,
                        steps=steps, image_shape=shape, has_gripper=has_gripper, has_trigger=TRIGGER in f)
    except (OSError, RuntimeError, KeyError, TypeError) as e:
        raise EpisodeError(f"{path}: unreadable ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    finally:
        f.close()


def find_trials(inputs: Iterable[str | Path]) -> tuple[list[TrialRef], list[tuple[Path, str]]]:
    """The finished trial files of each input (a dataset folder or one trial file), in
    input order and trial order within a folder, and the files left out because they are
    unreadable or inconsistent (path, reason).  A missing input, or a folder without
    trial files, is an error."""
    refs: list[TrialRef] = []
    broken: list[tuple[Path, str]] = []

    def add(f: Path, folder: Path) -> None:
        try:
            refs.append(probe(f, folder))
        except EpisodeError as e:
            reason = str(e)
            prefix = f"{f}: "
            broken.append((f, "not a usable trial file: " + (reason[len(prefix):] if reason.startswith(prefix)
                                                              else reason)))

    for item in inputs:
        p = Path(item)
        if p.is_dir():
            files = list_episodes(p)
            if not files:
                raise ExportError(f"{p}: no episode_*.hdf5 files")
            for f in files:
                add(f, p)
        elif p.is_file():
            add(p, p.parent)
        else:
            raise ExportError(f"{p}: no such file or folder")
    return refs, broken


def select_trials(refs: list[TrialRef], include_incomplete: bool) -> tuple[list[TrialRef], list[tuple[Path, str]]]:
    keep, left = [], []
    seen: dict[Path, Path] = {}
    for r in refs:
        real = r.path.resolve()
        if real in seen:
            raise ExportError(f"{r.path}: the same trial file is given twice")
        seen[real] = r.path
        if not r.has_gripper:
            left.append((r.path, "no gripper data (manual trial): no state or action"))
        elif r.steps == 0:
            left.append((r.path, "no steps"))
        elif not r.complete and not include_incomplete:
            left.append((r.path, f"complete = False (stop reason: {r.attrs.get('stop_reason', '?')}); "
                                 "--include-incomplete keeps it"))
        else:
            keep.append(r)
    return keep, left


def trials_to_export(inputs: Iterable[str | Path], include_incomplete: bool) -> tuple[list[TrialRef],
                                                                                 list[tuple[Path, str]]]:
    """The trials an export writes and the (file, reason) of every one it leaves out (broken
    files first); no trial at all is an :class:`ExportError` naming the first left out."""
    found, broken = find_trials(inputs)
    refs, left_out = select_trials(found, include_incomplete)
    left_out = broken + left_out
    if not refs:
        raise ExportError("no trials to export" + (f" ({len(left_out)} left out: {left_out[0][0]}: {left_out[0][1]})"
                                                   if left_out else ""))
    return refs, left_out


def camera_label(shape: tuple[int, int] | None) -> str:
    return "no camera" if shape is None else f"{shape[0]}x{shape[1]}"


def one_value(refs: list[TrialRef], what: str, key) -> Any:
    """The value ``key(ref)`` shared by every trial, or ExportError naming two that differ."""
    first = None
    for r in refs:
        v = key(r)
        if first is None:
            first = (r, v)
        elif v != first[1]:
            shown = camera_label if what == "camera size" else str
            raise ExportError(f"cannot mix {what}s: {first[0].path} has {shown(first[1])}, "
                              f"{r.path} has {shown(v)}")
    return None if first is None else first[1]


def finite_or_none(x: Any) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def check_finite(path: Path, **arrays: Any) -> None:
    """ExportError naming the trial and the first series with a NaN or an infinity: an
    export's statistics (and a policy trained on it) would be NaN or null."""
    for name, a in arrays.items():
        if a is None:
            continue
        x = np.asarray(a)
        if x.dtype.kind != "f":
            continue
        bad = ~np.isfinite(x)
        if bad.any():
            step = int(np.argwhere(bad)[0][0])
            what = "NaN" if np.isnan(x).any() else "infinite"
            raise ExportError(f"{path}: /{name} holds {int(bad.sum())} non-finite value(s) ({what}, first at step "
                              f"{step}); not exported (leave the trial out of the inputs)")


# ---------------------------------------------------------------------------
# Writing the output
# ---------------------------------------------------------------------------


@contextlib.contextmanager
def output_folder(out: str | Path, *, overwrite: bool = False, inputs: Iterable[str | Path] = (),
                  command: str | None = None) -> Iterator[Path]:
    """:func:`squeezelab.outputs.publish_folder` for an export or a merge: yields the
    temporary folder; a file-system error while it is written (a full disk, a read-only
    folder) becomes :class:`OutputWriteError` naming ``out``, and the temporary is removed."""
    out = Path(out)
    with publish_folder(out, overwrite=overwrite, inputs=inputs, command=command) as root:
        try:
            yield root
        except (ExportError, OutputRefused, OutputWriteError, EpisodeError):
            raise
        except OSError as e:                 # av.error.OSError and pyarrow's IO errors are OSErrors too
            raise write_error(out, e) from None


@contextlib.contextmanager
def h5_file(path: str | Path, mode: str = "w") -> Iterator[h5py.File]:
    """An HDF5 file written for an export or a merge (:func:`squeezelab.episodes.h5_writing`:
    flushed and closed at the end; after a failed write, its close, or a full disk, it is
    abandoned so the interpreter never crashes at exit).  A failure goes on as an OSError
    naming the file: the caller's temporary folder is removed with it."""
    path = Path(path)
    try:
        with _episodes.h5_writing(path, mode) as f:
            yield f
    except EpisodeError:
        raise
    except (OSError, RuntimeError) as e:
        raise OSError(getattr(e, "errno", None) or 0, str(e), str(path)) from None


def write_json(path: Path, data: Any, **kw: Any) -> None:
    """A JSON file inside the temporary output folder (it is published with the folder)."""
    with open(path, "w", encoding="utf-8") as f:
        f.write(json.dumps(data, **kw))


def copy_attrs(src: h5py.AttributeManager, dst: h5py.AttributeManager) -> None:
    for k, v in src.items():
        dst[k] = v
