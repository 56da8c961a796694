"""A dataset folder as one writer sees it: locked, recovered, numbered, listed.

Every command that writes trials (``collect``, ``eval``, ``reproduce``) opens
its output folder through :meth:`Dataset.open`, which

1. takes an exclusive lock (``flock`` on ``DIR/.lock``) held for the whole run --
   a second writer gets :class:`DatasetBusy` naming the folder and the holder's
   pid (exit code 2).  The kernel drops the lock when the process dies, even
   under SIGKILL, so a crash never leaves the folder locked;
2. recovers what a crashed writer left behind: each ``.episode_NNNN.hdf5.partial``
   that still reads as a trial is finished as ``complete = False``,
   ``stop_reason = "interrupted"``, ``recovered = True`` and put under its final
   name; one that does not read (killed before its first flush) is moved to
   ``DIR/lost+found/``.  Either way it is reported, and the numbering continues
   without a gap;
3. numbers new trials after the last finished one.

The manifest (``manifest.json``) is a summary for people and tools; the trial
files are the truth.  :meth:`Dataset.add_trial` updates it atomically; when that
fails (a full disk) the caller is told, and the trial file stays as it is.

Randomness of appended runs: a run's random draws (``P_init``, the simulated
bottle and people) derive from the run's seed *and* the dataset index of its
first trial (:func:`run_seed`), so re-running the same command into a folder
that already holds trials never repeats an earlier trial's draws.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import re
import shutil
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from squeezelab.clock import utc_timestamp
from squeezelab.episodes import (
    PHASE, TIME, TIMING_SCHEDULED, _TIME_COLUMNS, episode_name, list_episodes, manifest_entry, next_episode_index,
    read_manifest, write_manifest,
)

log = logging.getLogger(__name__)

LOCK = ".lock"
LOST_AND_FOUND = "lost+found"
_PARTIAL_RE = re.compile(r"^\.episode_(\d+)\.hdf5\.partial$")


class DatasetBusy(RuntimeError):
    """Another run holds the folder's lock; the message names the folder and the holder."""


class DatasetWriteError(RuntimeError):
    """Something of the dataset could not be written (the message says what and why)."""


def run_seed(seed: int, first_index: int) -> int:
    """The seed a run's randomness is drawn from: the run's own seed for a new dataset
    (index 0: reproducible as before), otherwise mixed with the index of its first trial."""
    if first_index <= 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), int(first_index), 0xDA7A]).generate_state(1)[0])


@dataclass
class Recovery:
    """What :meth:`Dataset.open` did with one leftover ``.partial`` file."""

    partial: str
    outcome: str            # "recovered" (now a trial file) | "moved" (to lost+found) | "listed" (in the manifest)
    target: str
    detail: str = ""

    def line(self) -> str:
        if self.outcome == "listed":
            return f"{self.partial}: missing from the manifest (its update failed); listed now"
        if self.outcome == "recovered":
            return f"{self.partial}: left by a run that died; recovered as {self.target} (complete = False)"
        return f"{self.partial}: left by a run that died, unreadable ({self.detail}); moved to {self.target}"


@dataclass
class Dataset:
    folder: Path
    next_index: int = 0
    recovered: list[Recovery] = field(default_factory=list)
    _fd: int | None = None

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, folder: str | Path, command: str = "") -> "Dataset":
        """Lock ``folder`` (created if needed) for this process, recover leftovers, number on."""
        folder = Path(folder)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise DatasetWriteError(f"cannot create the dataset folder {folder}: {e.strerror or e}") from None
        ds = cls(folder)
        ds._lock(command)
        try:
            ds.recovered = ds._recover_partials()
            ds.recovered += ds._list_unlisted()
            ds.next_index = ds._first_free_index()
        except BaseException:
            ds.close()
            raise
        for r in ds.recovered:
            log.warning("%s", r.line())
        return ds

    def _lock(self, command: str) -> None:
        path = self.folder / LOCK
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise DatasetWriteError(f"cannot lock {self.folder}: {e.strerror or e}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                os.close(fd)
                raise DatasetWriteError(f"cannot lock {self.folder}: {e.strerror or e}") from None
            holder = _read_holder(fd)
            os.close(fd)
            raise DatasetBusy(f"{self.folder} is being written by another squeezelab run ({holder}): "
                              f"wait for it to finish or choose another --out") from None
        info = f"pid {os.getpid()} on {socket.gethostname()}, since {utc_timestamp()}"
        if command:
            info += f", {command}"
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (info + "\n").encode(), 0)
        except OSError:
            pass                      # the lock holds; only the holder's description is missing
        self._fd = fd

    def close(self) -> None:
        """Release the lock (the lock file stays: removing it would race a waiting writer)."""
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> "Dataset":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ numbering
    def _first_free_index(self) -> int:
        # After recovery no leftover .partial is in the folder: the next index follows the files.
        return next_episode_index(self.folder)

    def allocate(self) -> int:
        """The index of the next trial of this run."""
        i = self.next_index
        self.next_index += 1
        return i

    def first_group(self, key: str = "bottle") -> int:
        """The next bottle (or person) number: after the highest one the folder's trials used."""
        seen = []
        for t in self.read_manifest().get("trials", []):
            v = t.get(key)
            if isinstance(v, int):
                seen.append(v)
        return max(seen, default=-1) + 1

    # ------------------------------------------------------------------ manifest
    def read_manifest(self) -> dict[str, Any]:
        return read_manifest(self.folder)

    def add_run(self, entry: dict[str, Any]) -> None:
        """Record a run's start (raises :class:`DatasetWriteError` when the manifest cannot be written)."""
        m = self.read_manifest()
        m["runs"].append({"started": utc_timestamp(), **entry})
        self._write_manifest(m)

    def add_trial(self, path: Path, attrs: dict[str, Any], steps: int, sigma: float | None,
                  **extra: Any) -> None:
        """List a finished trial file (raises :class:`DatasetWriteError`; the file itself stays)."""
        m = self.read_manifest()
        m["trials"] = [t for t in m["trials"] if t.get("file") != path.name]
        entry = manifest_entry(path, attrs, steps, sigma)
        entry.update({k: v for k, v in extra.items() if v is not None})
        m["trials"].append(entry)
        self._write_manifest(m)

    def _write_manifest(self, m: dict[str, Any]) -> None:
        try:
            write_manifest(self.folder, m)
        except OSError as e:
            tmp = self.folder / ".manifest.json.tmp"
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
            raise DatasetWriteError(f"{self.folder / 'manifest.json'} could not be updated "
                                    f"({e.strerror or e})") from None

    # ------------------------------------------------------------------ recovery
    def _list_unlisted(self) -> list[Recovery]:
        """List trial files the manifest misses (its update failed, e.g. on a full disk)."""
        listed = {t.get("file") for t in self.read_manifest().get("trials", [])}
        out: list[Recovery] = []
        for p in list_episodes(self.folder):
            if p.name in listed:
                continue
            try:
                with h5py.File(p, "r") as f:
                    attrs = {k: (v.decode() if isinstance(v, bytes) else (v.item() if isinstance(v, np.generic) else v))
                             for k, v in f.attrs.items() if k != "config"}
                    steps = int(f[TIME].shape[0]) if TIME in f else 0
                self.add_trial(p, attrs, steps, None, relisted=True)
            except (OSError, KeyError, ValueError, RuntimeError, DatasetWriteError) as e:
                log.error("%s is not in the manifest and could not be listed: %s", p.name, e)
                continue
            out.append(Recovery(p.name, "listed", p.name))
        return out

    def _recover_partials(self) -> list[Recovery]:
        out: list[Recovery] = []
        partials = sorted((p for p in self.folder.iterdir() if _PARTIAL_RE.match(p.name)),
                          key=lambda p: int(_PARTIAL_RE.match(p.name).group(1)))
        for p in partials:
            index = int(_PARTIAL_RE.match(p.name).group(1))
            final = self.folder / episode_name(index)
            problem = None if not final.exists() else f"{final.name} already exists"
            info: dict[str, Any] = {}
            if problem is None:
                problem, info = _finish_partial(p)
            if problem is None:
                try:
                    os.link(p, final)          # never replaces an existing file
                    p.unlink()
                except OSError as e:
                    problem = f"could not rename it ({e.strerror or e})"
            if problem is None:
                out.append(Recovery(p.name, "recovered", final.name))
                try:
                    self.add_trial(final, info["attrs"], info["steps"], None, recovered=True)
                except DatasetWriteError as e:
                    log.error("%s", e)
                continue
            target = _move_aside(p, self.folder / LOST_AND_FOUND)
            out.append(Recovery(p.name, "moved", f"{LOST_AND_FOUND}/{target.name}", problem))
        return out


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 400, 0).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return text or "holder unknown"


def _finish_partial(p: Path) -> tuple[str | None, dict[str, Any]]:
    """Close a crashed writer's file as an interrupted trial.  Returns (problem, info)."""
    try:
        with h5py.File(p, "r+") as f:
            if TIME not in f or "agent" not in f.attrs:
                return "no trial data in it", {}
            t = f[TIME][...]
            if len(t) == 0:
                return "no step was written before the run died", {}
            # The writer keeps raw clock times until it finishes; regulation started at
            # the first regulate step's deadline (no regulate step: the last step).
            t_origin = float(t[-1])
            if PHASE in f and TIMING_SCHEDULED in f:
                ph = f[PHASE][...]
                sch = f[TIMING_SCHEDULED][...]
                reg = np.flatnonzero(ph == 1)
                if len(reg) and len(sch) > reg[0]:
                    t_origin = float(sch[reg[0]])
            for name in _TIME_COLUMNS:
                if name in f and f[name].shape[0]:
                    f[name][...] = f[name][...] - t_origin
            f.attrs["t_origin"] = t_origin
            f.attrs["complete"] = False
            f.attrs["stop_reason"] = "interrupted"
            f.attrs["recovered"] = True
            f.attrs["fault"] = "recovered: the writing process died during this trial"
            tt = f[TIME][...]
            f.attrs["duration_s"] = float(tt[-1]) if tt[-1] > 0 else 0.0
            attrs = {k: (v.decode() if isinstance(v, bytes) else (v.item() if isinstance(v, np.generic) else v))
                     for k, v in f.attrs.items() if k != "config"}
            return None, {"attrs": attrs, "steps": int(len(tt))}
    except (OSError, KeyError, ValueError, RuntimeError) as e:
        return (str(e).splitlines()[0] if str(e) else type(e).__name__)[:120], {}


def _move_aside(p: Path, folder: Path) -> Path:
    folder.mkdir(exist_ok=True)
    name = p.name.lstrip(".")
    target = folder / name
    k = 1
    while target.exists():
        target = folder / f"{name}.{k}"
        k += 1
    shutil.move(str(p), str(target))
    return target


def describe_command() -> str:
    """The command line, for the lock file."""
    return " ".join(Path(sys.argv[0]).name if i == 0 else a for i, a in enumerate(sys.argv))[:200]
