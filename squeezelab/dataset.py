"""A dataset folder as one writer sees it: locked, recovered, numbered, listed.

Every command that writes trials (``collect``, ``eval``, ``reproduce``) opens
its output folder through :meth:`Dataset.open`, which

1. takes two exclusive locks held for the whole run: the output lock beside the
   folder (``PARENT/.NAME.lock``, :func:`squeezelab.outputs.lock_output`, the one
   ``export`` and ``merge`` take before they publish a folder there) and the
   folder's own ``DIR/.lock`` (the one ``--overwrite`` takes before it replaces a
   dataset).  A second writer gets :class:`DatasetBusy` (an
   :class:`~squeezelab.outputs.OutputBusy`) naming the folder and the holder's pid
   (exit code 2).  Where the parent folder is not writable but the dataset folder
   is, the inner lock alone is taken.  The kernel drops the locks when the process
   dies, even under SIGKILL, so a crash never leaves the folder locked.  A
   ``--out`` that is a file is refused (:class:`~squeezelab.outputs.OutputRefused`);
2. rebuilds a damaged ``manifest.json`` from the trial files (the old one kept as
   ``manifest.json.damaged-<n>``) and says so;
3. recovers what a crashed writer left behind, idempotently (a process killed
   during the recovery itself leaves a state the next start completes to the same
   result):

   * a ``.partial`` the writer finalised (``finalised = True``: killed just before
     the link) is published as the writer finished it (``complete`` as it set it),
     and so is a finalised ``.episode_NNNN.hdf5.finishing`` (a recovery killed just
     before its link);
   * a ``.partial`` or ``.finishing`` that is already the final file (killed between
     the link and the unlink) is just removed;
   * otherwise a ``.partial`` that still reads as a trial is finished again from
     scratch, into a new ``.finishing`` file (the ``.partial`` is only read: a
     writer killed in its time shift left each column where the shift's record
     says, and none is shifted twice), as ``complete = False``, ``stop_reason =
     "interrupted"``, ``recovered = True``, cut to the steps every per-step dataset
     holds (what was cut recorded in ``recovery_cut``), and put under its final
     name; one that does not read (killed before its first flush) is moved to
     ``DIR/lost+found/``.

   Either way it is reported (in :attr:`Dataset.recovered`, for the caller to print:
   it is logged only at INFO level, so that it is not said twice), and the
   numbering continues without a gap;
4. numbers new trials after the last finished one.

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
    MANIFEST, RECOVERY_STREAM_MARGIN_S, TIME, EpisodeError, TrialDataMissing, episode_name, finish_and_publish, finishing_path, is_finalised,
    list_episodes, manifest_entry, next_episode_index, publish_finished, read_manifest, rebuild_manifest,
    write_manifest,
)
from squeezelab.outputs import OutputBusy, OutputLock, OutputRefused, OutputWriteError, lock_output

log = logging.getLogger(__name__)

LOCK = ".lock"
LOST_AND_FOUND = "lost+found"
_PARTIAL_RE = re.compile(r"^\.episode_(\d+)\.hdf5\.partial$")
_LEFTOVER_RE = re.compile(r"^\.episode_(\d+)\.hdf5\.(partial|finishing)$")
RECOVERED_FAULT = "recovered: the writing process died during this trial"


class DatasetBusy(OutputBusy):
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
    # "recovered" (now a trial file) | "published" (finished by the writer, now under its
    # final name) | "cleaned" (a leftover name of a published file, removed) | "moved" (to
    # lost+found) | "listed" (in the manifest) | "manifest" (manifest.json rebuilt)
    outcome: str
    target: str
    detail: str = ""

    def line(self) -> str:
        if self.outcome == "listed":
            return f"{self.partial}: missing from the manifest (its update failed); listed now"
        if self.outcome == "recovered":
            cut = f"; {self.detail}" if self.detail else ""
            return f"{self.partial}: left by a run that died; recovered as {self.target} (complete = False){cut}"
        if self.outcome == "published":
            return f"{self.partial}: finished by a run that died before publishing it; published as {self.target}"
        if self.outcome == "cleaned":
            return f"{self.partial}: a leftover name of {self.target} (the run died while publishing it); removed"
        if self.outcome == "manifest":
            return f"{MANIFEST}: damaged ({self.detail}); rebuilt from the trial files, the old one kept as {self.target}"
        return f"{self.partial}: left by a run that died, unreadable ({self.detail}); moved to {self.target}"


@dataclass
class Dataset:
    folder: Path
    next_index: int = 0
    recovered: list[Recovery] = field(default_factory=list)
    _fd: int | None = None
    _outer: OutputLock | None = None

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, folder: str | Path, command: str = "", *, output_lock: OutputLock | None = None) -> "Dataset":
        """Lock ``folder`` (created if needed) for this process, recover leftovers, number on.

        ``output_lock``: the caller already holds ``lock_output(folder)`` (a command that
        locks its output before it knows it will write trials into it); it is used, not
        taken again -- two ``flock`` calls on two descriptors of one lock file exclude each
        other even within one process -- and :meth:`close` leaves it to the caller."""
        folder = Path(folder)
        if os.path.lexists(folder) and not folder.is_dir():
            raise OutputRefused(f"{folder} is a file, not a dataset folder; give a folder as --out")
        ds = cls(folder)
        try:
            if output_lock is None or not output_lock.held:
                ds._lock_outer(command)
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except FileExistsError:
                raise OutputRefused(f"{folder}: it, or a folder above it, is a file; give a folder as --out") \
                    from None
            except OSError as e:
                raise DatasetWriteError(f"cannot create the dataset folder {folder}: {e.strerror or e}") from None
            ds._lock(command)
            # a manifest update killed before its rename: the manifest itself is whole
            (folder / f".{MANIFEST}.tmp").unlink(missing_ok=True)
            ds.recovered = ds._check_manifest()
            ds.recovered += ds._recover_partials()
            ds.recovered += ds._list_unlisted()
            ds.next_index = ds._first_free_index()
        except BaseException:
            ds.close()
            raise
        for r in ds.recovered:
            # The caller reports them (squeezelab.session prints them): logged at INFO only,
            # so that a command line does not show every line twice.
            log.info("%s", r.line())
        return ds

    def _lock_outer(self, command: str) -> None:
        """The output lock beside the folder, which export/merge take before they publish there."""
        try:
            self._outer = lock_output(Path(os.path.abspath(self.folder)), command or None)
        except OutputBusy as e:
            raise DatasetBusy(str(e)) from None
        except OutputWriteError:
            if not (self.folder.is_dir() and os.access(self.folder, os.W_OK)):
                raise
            self._outer = None      # a read-only parent: the folder's own lock alone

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
        """Release the locks (the lock files stay: removing one would race a waiting writer)."""
        try:
            if self._fd is not None:
                try:
                    fcntl.flock(self._fd, fcntl.LOCK_UN)
                finally:
                    os.close(self._fd)
                    self._fd = None
        finally:
            if self._outer is not None:
                self._outer.release()
                self._outer = None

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
    def _check_manifest(self) -> list[Recovery]:
        """Rebuild a damaged manifest from the trial files (under the lock), keeping the old one."""
        path = self.folder / MANIFEST
        try:
            read_manifest(self.folder)
            return []
        except EpisodeError as e:
            reason = str(e).partition("unreadable manifest (")[2].rpartition(")")[0] or str(e)
        data, bad = rebuild_manifest(self.folder)
        for line in bad:
            log.error("%s: not listed in the rebuilt manifest: %s", self.folder, line)
        n = 1
        while os.path.lexists(self.folder / f"{MANIFEST}.damaged-{n}"):
            n += 1
        kept = self.folder / f"{MANIFEST}.damaged-{n}"
        try:
            os.link(path, kept)          # the damaged one stays until the new one replaces it
            self._write_manifest(data)
        except OSError as e:
            raise DatasetWriteError(f"{path} is damaged ({reason}) and could not be rebuilt "
                                    f"({e.strerror or e})") from None
        return [Recovery(MANIFEST, "manifest", kept.name, f"{reason}; {len(data['trials'])} trial(s) listed")]

    def _list_unlisted(self) -> list[Recovery]:
        """List trial files the manifest misses (its update failed, e.g. on a full disk)."""
        listed = {t.get("file") for t in self.read_manifest().get("trials", [])}
        out: list[Recovery] = []
        for p in list_episodes(self.folder):
            if p.name in listed:
                continue
            try:
                with h5py.File(p, "r", locking=False) as f:
                    attrs = _attrs_of(f)
                    steps = int(f[TIME].shape[0]) if TIME in f else 0
                extra = {"recovered": True} if attrs.get("recovered") else {}
                self.add_trial(p, attrs, steps, None, relisted=True, **extra)
            except (OSError, KeyError, ValueError, RuntimeError, DatasetWriteError) as e:
                log.error("%s is not in the manifest and could not be listed: %s", p.name, e)
                continue
            out.append(Recovery(p.name, "listed", p.name))
        return out

    def _recover_partials(self) -> list[Recovery]:
        """Finish or clean what a killed writer (or a killed recovery) left, index by index."""
        indices = sorted({int(m.group(1)) for p in self.folder.iterdir() if (m := _LEFTOVER_RE.match(p.name))})
        out: list[Recovery] = []
        for index in indices:
            r = self._recover_one(index)
            if r is not None:
                out.append(r)
        return out

    def _recover_one(self, index: int) -> Recovery | None:
        final = self.folder / episode_name(index)
        partial = self.folder / f".{final.name}.partial"
        finishing = finishing_path(final)
        if final.exists():
            # Killed between the link and the unlinks: the .finishing is the final file, and
            # the .partial is what it was made from (an older writer linked the .partial itself).
            if _same_file(finishing, final) or _same_file(partial, final):
                name = (partial if partial.exists() else finishing).name
                partial.unlink(missing_ok=True)
                finishing.unlink(missing_ok=True)
                return Recovery(name, "cleaned", final.name)
            finishing.unlink(missing_ok=True)    # derived from the .partial; the conflict is the .partial's
            if not partial.exists():
                return None
            target = _move_aside(partial, self.folder / LOST_AND_FOUND)
            return Recovery(partial.name, "moved", f"{LOST_AND_FOUND}/{target.name}", f"{final.name} already exists")
        # Finished by the writer (or by a recovery) and killed before the link: publish it.
        for done in (finishing, partial):
            if done.exists() and is_finalised(done):
                try:
                    if done is finishing:
                        publish_finished(finishing, partial, final)
                    else:
                        os.link(partial, final)
                        partial.unlink()
                except OSError as e:
                    log.error("%s: could not be published (%s)", done.name, e.strerror or e)
                    return None
                attrs = self._list(final, "published")
                if attrs.get("recovered"):      # a recovery's own file, killed before its link
                    return Recovery(partial.name, "recovered", final.name)
                return Recovery(done.name, "published", final.name)
        finishing.unlink(missing_ok=True)   # not finalised: written again from the .partial
        if not partial.exists():
            return None
        problem, info = _finish_partial(partial, final)
        if problem is None:
            self._list(final, "recovered", info)
            cut = info.get("cut") or {}
            detail = ""
            if cut:
                detail = "cut to the steps every dataset holds: " + ", ".join(
                    f"/{name} {a} -> {b}" for name, (a, b) in cut.items())
            return Recovery(partial.name, "recovered", final.name, detail)
        finishing.unlink(missing_ok=True)
        target = _move_aside(partial, self.folder / LOST_AND_FOUND)
        return Recovery(partial.name, "moved", f"{LOST_AND_FOUND}/{target.name}", problem)

    def _list(self, final: Path, how: str, info: dict[str, Any] | None = None) -> dict[str, Any]:
        """List a trial recovery put under its final name; returns its attributes ({} unread)."""
        try:
            if info is None:
                with h5py.File(final, "r", locking=False) as f:
                    info = {"attrs": _attrs_of(f), "steps": int(f[TIME].shape[0])}
            extra = {"recovered": True} if info["attrs"].get("recovered") else {"published_by_recovery": True}
            self.add_trial(final, info["attrs"], info["steps"], None, **extra)
            return info["attrs"]
        except (OSError, KeyError, ValueError, RuntimeError) as e:
            log.error("%s: could not be listed (%s); the next start lists it", final.name, e)
        except DatasetWriteError as e:
            log.error("%s", e)
            return info["attrs"] if info else {}
        return {}


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 400, 0).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return text or "holder unknown"


def _attrs_of(f: h5py.File) -> dict[str, Any]:
    return {k: (v.decode() if isinstance(v, bytes) else (v.item() if isinstance(v, np.generic) else v))
            for k, v in f.attrs.items() if k != "config"}


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _finish_partial(p: Path, final: Path) -> tuple[str | None, dict[str, Any]]:
    """Finish a crashed writer's file as an interrupted trial and publish it as ``final``
    (``p`` itself is only read, but on a full disk).  Returns (problem, info)."""
    try:
        info = finish_and_publish(p, final, t_origin=None, need_steps=True, copy=True,
                                  stream_margin=RECOVERY_STREAM_MARGIN_S, attrs={
            "complete": False, "stop_reason": "interrupted", "recovered": True, "fault": RECOVERED_FAULT})
        return None, info
    except TrialDataMissing as e:
        return str(e), {}
    except (OSError, KeyError, ValueError, RuntimeError, TypeError) as e:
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
