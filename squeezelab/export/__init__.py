"""Getting squeezelab trials out to other tools, and folders of trials together.

* :mod:`squeezelab.export.lerobot` -- a LeRobot v3.0 dataset (pyarrow + PyAV, extra ``[export]``);
* :mod:`squeezelab.export.act` -- files the original ACT loader (tonyzhaozh/act ``utils.py``) reads;
* :mod:`squeezelab.export.merge` -- one squeezelab dataset from several folders or rigs.

All of them read trials through :mod:`squeezelab.episodes` and write their output
into a hidden temporary folder beside ``OUT`` that is renamed into place when
everything is written, so an interrupted run never leaves a half-written dataset
under the final name.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import h5py

from squeezelab.episodes import (
    ACTION, IMAGES, QPOS, EpisodeError, episode_index, list_episodes, open_episode, read_attrs,
)


class ExportError(ValueError):
    """Bad input for an export or a merge (exit code 2): one line, naming what is wrong."""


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


def probe(path: Path, folder: Path | None = None) -> TrialRef:
    """Read a trial's attributes and shapes (not its data)."""
    from squeezelab.episodes import TIME, TRIGGER

    f = open_episode(path)
    try:
        attrs = read_attrs(f)
        for name in ("agent", "complete", "schema_version"):
            if name not in attrs:
                raise EpisodeError(f"{path}: missing attribute {name}")
        if TIME not in f:
            raise EpisodeError(f"{path}: missing /{TIME}")
        steps = int(f[TIME].shape[0])
        shape = None
        if IMAGES in f:
            ds = f[IMAGES]
            if ds.ndim != 4 or ds.shape[0] != steps or ds.shape[3] != 3:
                raise EpisodeError(f"{path}: /{IMAGES} has shape {ds.shape} for {steps} steps")
            shape = (int(ds.shape[1]), int(ds.shape[2]))
        has_gripper = QPOS in f and ACTION in f
        return TrialRef(path=Path(path), folder=Path(folder) if folder else Path(path).parent, attrs=attrs,
                        steps=steps, image_shape=shape, has_gripper=has_gripper, has_trigger=TRIGGER in f)
    except OSError as e:
        raise EpisodeError(f"{path}: unreadable ({e})") from None
    finally:
        f.close()


def find_trials(inputs: Iterable[str | Path]) -> list[TrialRef]:
    """The finished trial files of each input (a dataset folder or one trial file), in
    input order and trial order within a folder.  A missing input is an error."""
    refs: list[TrialRef] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            files = list_episodes(p)
            if not files:
                raise ExportError(f"{p}: no episode_*.hdf5 files")
            refs.extend(probe(f, p) for f in files)
        elif p.is_file():
            refs.append(probe(p, p.parent))
        else:
            raise ExportError(f"{p}: no such file or folder")
    return refs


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


@contextlib.contextmanager
def atomic_folder(out: str | Path, *, overwrite: bool = False) -> Iterator[Path]:
    """A temporary folder beside ``out`` that becomes ``out`` when the block ends
    without an error (and is removed when it raises or the process is stopped
    before).  ``out`` must not exist, or be an empty folder, unless ``overwrite``."""
    out = Path(out)
    if out.exists():
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        elif not overwrite:
            raise ExportError(f"{out} exists; give a new folder (or --overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        yield tmp
        _fsync_tree(tmp)
        if out.exists():                      # --overwrite: move the old one aside first
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            with contextlib.suppress(OSError):
                fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)




def copy_attrs(src: h5py.AttributeManager, dst: h5py.AttributeManager) -> None:
    for k, v in src.items():
        dst[k] = v
