"""The episode schema: one HDF5 file per trial.  Every name lives here.

Everything else reads and writes trials through this module.  The layout
follows the original ACT loader (``/observations/qpos``,
``/observations/images/<cam>``, ``/action``, root attribute ``sim``), so
ACT-style training code can read the files; the rest is squeezelab's.

Datasets (T = control steps, N = scale readings, M = pressure notifications)::

    /time                        (T,)      float64  s since regulation started
                                                    (negative: the squeeze to P_init)
    /phase                       (T,)      int8     0 squeeze to P_init, 1 regulate
    /observations/qpos           (T, 13)   float32  opening (mm), 4 taxels x (fx, fy, fz) N
    /observations/images/wrist   (T, H, W, 3) uint8 one frame per chunk     [absent: manual]
    /observations/pressure       (T,)      float64  Pa absolute (privileged)
    /observations/trigger        (T,)      float32  Gello trigger 0..1      [teleop only]
    /observations/age            (T, 4)    float32  age (s) of pressure, opening, tactile, image
    /action                      (T, 1)    float32  relative gripper move (mm), as applied
    /agent/action                (T, 1)    float32  the agent's raw output, before safety limits
    /command/width               (T,)      float32  commanded opening after the move (mm)
    /timing/tick                 (T,)      int64    deadline index (gaps = overruns)
    /timing/scheduled            (T,)      float64  deadline, s (same time base as /time)
    /timing/actual               (T,)      float64  measured wake-up, s
    /timing/compute              (T,)      float32  s spent in the step (observe, act, command)
    /scale/time, /scale/weight   (N,)      float64  every scale reading: s, g
    /scale/stable                (N,)      bool
    /bottle/time, /bottle/pressure (M,)    float64  every pressure notification: s, Pa

Root attributes: see :data:`REQUIRED_ATTRS` and :data:`OPTIONAL_ATTRS`.

Manual trials (a person squeezes the bottle by hand) have no gripper and no
camera: ``/observations/qpos``, ``/observations/images/wrist``, ``/action`` and
``/command/width`` may be absent; ``/time`` and ``/observations/pressure`` are
then the bottle's own notifications.

Files are written by :class:`EpisodeWriter` in a background thread under a
temporary name (``.episode_0007.hdf5.partial``), append-only, in raw clock times,
and put under the final name (``link``, never over an existing file) only when
finished, so a file with the final name is always whole.  A trial cut short
(Ctrl-C, fault) is still finished, renamed and flagged ``complete = False``.
Finishing shifts the time columns to the regulation start exactly once, and a
process killed at any point of it leaves a state the next start completes:

* the writer finishes its own file in place, restartably (:func:`shift_in_place`
  records ``shift_pending``, then ``time_shifted``), and sets ``finalised = True``
  last; a ``.partial`` that is finalised was killed just before the link and is
  published as the writer finished it;
* recovery (:mod:`squeezelab.dataset`) never edits what it finds: it writes the
  finished trial as a new file, ``.episode_0007.hdf5.finishing``
  (:func:`finish_trial_file`: each time column taken where it stands, shifted
  once; every per-step dataset cut to the steps all of them hold), sets
  ``finalised`` on it last and links it (:func:`publish_finished`).  A recovery
  killed anywhere is simply done again, to the same file.

:func:`check_trial_file` is the consistency check every reader applies (equal
per-step lengths, a numeric, finite, non-decreasing ``/time``, streams inside
the steps' span): an inconsistent file is refused by name.
"""

from __future__ import annotations

import errno
import contextlib
import hashlib
import json
import math
import os
import queue
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import h5py
import numpy as np

from squeezelab import SCHEMA_VERSION, __version__
from squeezelab.clock import Clock, utc_timestamp
from squeezelab.outputs import redirect_to_devnull

# ---------------------------------------------------------------------------
# Names
# ---------------------------------------------------------------------------

TIME = "time"
PHASE = "phase"
QPOS = "observations/qpos"
IMAGE_CAM = "wrist"
IMAGES = f"observations/images/{IMAGE_CAM}"
PRESSURE = "observations/pressure"
TRIGGER = "observations/trigger"
AGE = "observations/age"
ACTION = "action"
AGENT_ACTION = "agent/action"
COMMAND_WIDTH = "command/width"
TIMING_TICK = "timing/tick"
TIMING_SCHEDULED = "timing/scheduled"
TIMING_ACTUAL = "timing/actual"
TIMING_COMPUTE = "timing/compute"
SCALE_TIME = "scale/time"
SCALE_WEIGHT = "scale/weight"
SCALE_STABLE = "scale/stable"
BOTTLE_TIME = "bottle/time"
BOTTLE_PRESSURE = "bottle/pressure"

# Root attribute of a learned policy's rollouts: the agent that collected its training
# data ("pi", "teleop"); `squeezelab score` pairs such trials with the paper's Π_PI / Π_Teleop.
TRAINED_ON = "trained_on"

#: The fingertip's taxels (a 2x2 grid), each giving a 3-D force (fx, fy, fz) in N.
TAXELS = 4
FORCE_AXES = ("fx", "fy", "fz")
#: Shape of one tactile reading: (taxel, axis).
TACTILE_SHAPE: tuple[int, int] = (TAXELS, len(FORCE_AXES))
QPOS_NAMES: tuple[str, ...] = ("width_mm",) + tuple(
    f"taxel{i}_{axis}_n" for i in range(TAXELS) for axis in FORCE_AXES
)
#: The policy's state: the opening, then every taxel's forces (13).
STATE_DIM = len(QPOS_NAMES)
AGE_NAMES: tuple[str, ...] = ("pressure", "width", "tactile", "image")

PHASE_SQUEEZE = 0
PHASE_REGULATE = 1

STOP_REASONS = ("scale", "w_min", "timeout", "interrupted", "fault")

REQUIRED_ATTRS = (
    "sim", "agent", "stop_reason", "complete", "p_rest", "p_init", "setpoint",
    "bottle", "trial", "schema_version", "software_version", "config",
)
OPTIONAL_ATTRS = (
    "trial_in_bottle", "seed", "started_at", "rate_hz", "overruns", "p_upright",
    "qpos_names", "age_names", "image_height", "image_width", "fault", "duration_s",
    "operator", "person", "checkpoint_id", "checkpoint_path", "dataset_id", "t_origin", TRAINED_ON,
)
# Root attributes `squeezelab merge` adds to each trial it copies: where it came from
# (folder, file, rig name, run in that folder's manifest, file index, trial, bottle, sha256).
SOURCE_ATTRS = (
    "source_folder", "source_file", "source_rig", "source_run", "source_index", "source_trial",
    "source_bottle", "source_sha256",
)
OPTIONAL_ATTRS = OPTIONAL_ATTRS + SOURCE_ATTRS + ("merged_by",)
# Datasets only in `squeezelab export --format act` files (the original ACT loader's layout):
# a zero /observations/qvel (ACT reads it), and True on the steps padded to the common length.
ACT_QVEL = "observations/qvel"
ACT_IS_PAD = "observations/is_pad"

# Root attributes of the finishing step (see shift_in_place, finish_trial_file).
FINALISED = "finalised"            # set last on a finished file: everything before it is on disk
TIME_SHIFTED = "time_shifted"      # the time columns count from t_origin (never shifted again)
SHIFT_PENDING = "shift_pending"    # an in-place shift under way: the reader refuses such a file
RECOVERY_CUT = "recovery_cut"      # JSON {dataset: [rows before, rows after]} of what recovery cut

#: Datasets with one row per control step (all must have the same length).
PER_STEP = (TIME, PHASE, QPOS, IMAGES, PRESSURE, TRIGGER, AGE, ACTION, AGENT_ACTION, COMMAND_WIDTH,
            TIMING_TICK, TIMING_SCHEDULED, TIMING_ACTUAL, TIMING_COMPUTE, ACT_QVEL, ACT_IS_PAD)
#: The streams: each group's columns have one length of their own.
STREAMS = {"scale": (SCALE_TIME, SCALE_WEIGHT, SCALE_STABLE), "bottle": (BOTTLE_TIME, BOTTLE_PRESSURE)}
#: Stream samples may lie this far outside the steps' span (the scale reading that stops a
#: trial lands after its last step): what the reader accepts.
STREAM_MARGIN_S = 5.0
#: What recovery keeps of a stream beyond the last step it keeps (the samples of steps it
#: cut, or that were never written, are not part of the trial).
RECOVERY_STREAM_MARGIN_S = 1.0
REQUIRED_DATASETS = (TIME, PRESSURE)

MANIFEST = "manifest.json"
EPISODE_GLOB = "episode_*.hdf5"
_EPISODE_RE = re.compile(r"^episode_(\d+)\.hdf5$")


def episode_name(index: int) -> str:
    return f"episode_{index:04d}.hdf5"


def episode_index(path: str | Path) -> int | None:
    m = _EPISODE_RE.match(Path(path).name)
    return int(m.group(1)) if m else None


def list_episodes(folder: str | Path) -> list[Path]:
    """Finished trial files in a dataset folder, in trial order."""
    folder = Path(folder)
    found = [p for p in folder.glob(EPISODE_GLOB) if episode_index(p) is not None]
    return sorted(found, key=lambda p: episode_index(p))


def next_episode_index(folder: str | Path) -> int:
    existing = [episode_index(p) for p in list_episodes(folder)]
    partial = [
        int(m.group(1)) for p in Path(folder).glob(".episode_*.hdf5.*")
        if (m := re.match(r"^\.episode_(\d+)\.hdf5\.(partial|finishing)$", p.name))
    ]
    return max(existing + partial, default=-1) + 1


# ---------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------


@dataclass(slots=True)
class StepRecord:
    """One control step, as the loop hands it to the writer."""

    t: float
    phase: int
    qpos: np.ndarray | None          # (13,) float32
    image: np.ndarray | None         # (H, W, 3) uint8
    pressure: float
    ages: tuple[float, float, float, float]
    action: float | None
    agent_action: float | None
    command_width: float | None
    tick: int
    scheduled: float
    actual: float
    compute: float
    trigger: float | None = None


class EpisodeWriteError(RuntimeError):
    pass


# Per-step columns: name -> (dtype, per-step shape, attribute of StepRecord)
_COLUMNS: dict[str, tuple[Any, tuple[int, ...], str]] = {
    TIME: (np.float64, (), "t"),
    PHASE: (np.int8, (), "phase"),
    PRESSURE: (np.float64, (), "pressure"),
    AGE: (np.float32, (4,), "ages"),
    TIMING_TICK: (np.int64, (), "tick"),
    TIMING_SCHEDULED: (np.float64, (), "scheduled"),
    TIMING_ACTUAL: (np.float64, (), "actual"),
    TIMING_COMPUTE: (np.float32, (), "compute"),
}
_GRIPPER_COLUMNS = {
    QPOS: (np.float32, (STATE_DIM,), "qpos"),
    ACTION: (np.float32, (1,), "action"),
    AGENT_ACTION: (np.float32, (1,), "agent_action"),
    COMMAND_WIDTH: (np.float32, (), "command_width"),
}
_TRIGGER_COLUMNS = {TRIGGER: (np.float32, (), "trigger")}
_TIME_COLUMNS = (TIME, TIMING_SCHEDULED, TIMING_ACTUAL, SCALE_TIME, BOTTLE_TIME)


class _Chunk:
    """Preallocated column buffers for up to ``n`` steps, filled on the producer side
    (a few assignments per step) and handed whole to the writer thread."""

    def __init__(self, cols: dict[str, tuple[Any, tuple[int, ...], str]], n: int,
                 image_shape: tuple[int, int] | None) -> None:
        self.cols = cols
        self.data = {name: np.full((n,) + shape, np.nan if np.dtype(dt).kind == "f" else 0, dtype=dt)
                     for name, (dt, shape, _) in cols.items()}
        self.images = np.zeros((n,) + tuple(image_shape) + (3,), np.uint8) if image_shape else None
        self.n = 0
        self.scale: tuple[list, list, list] = ([], [], [])
        self.bottle: tuple[list, list] = ([], [])

    def add(self, rec: "StepRecord") -> None:
        i = self.n
        for name, (_, _, attr) in self.cols.items():
            v = getattr(rec, attr)
            if v is not None:
                self.data[name][i] = v
        if self.images is not None and rec.image is not None and rec.image.shape == self.images.shape[1:]:
            self.images[i] = rec.image
        self.n = i + 1

    @property
    def full(self) -> bool:
        return self.n >= len(next(iter(self.data.values())))


class EpisodeWriter:
    """Writes one trial file from a background thread; the control loop never waits on disk.

    ``append`` copies a step into preallocated column buffers (cheap);
    every ``flush_every`` steps, or once ``flush_s`` seconds of wall time have
    passed since the last hand-over, the buffer goes to the writer thread, which
    appends it to the file and flushes it -- so a process killed mid-trial loses
    at most about ``flush_s`` of the trial (the next start recovers the rest).  ``add_scale``/``add_pressure`` ride along
    with the next chunk.  ``finish`` hands over the rest and asks the thread to
    set the final attributes, close the file and rename it into place;
    ``wait`` blocks until that is done (call it through ``asyncio.to_thread``).

    The hand-over queue is bounded: when more than ``max_backlog_bytes`` of chunks
    (at least four chunks' worth) are queued but not yet written, the writer is
    ``failed`` ("the writer cannot keep up: N chunks behind") and takes no more
    steps; the loop then ends the trial as a fault, and ``finish`` still writes
    what was queued (the file ends at the last chunk handed over).  The bound is
    in bytes, not seconds of data: on the simulated clock a trial's seconds pass
    much faster than the wall's, and what must not grow without limit is memory.
    """

    #: Default bound of the queued, unwritten chunks (bytes).
    MAX_BACKLOG_BYTES = 256 * 2**20

    def __init__(
        self,
        path: str | Path,
        attrs: dict[str, Any],
        image_shape: tuple[int, int] | None,
        compression: str = "lzf",
        flush_every: int = 150,
        with_gripper: bool = True,
        with_trigger: bool = False,
        frames_per_write: int | None = None,
        flush_s: float = 1.0,
        max_backlog_bytes: int | None = None,
    ) -> None:
        """``frames_per_write``: write images in pieces of this many frames.  h5py
        holds the GIL while it writes (and compresses); on the real-time clock short
        pieces keep each hold well under a control deadline's tolerance."""
        self.path = Path(path)
        self.tmp = partial_path(self.path)
        self.finishing = finishing_path(self.path)
        self.attrs = dict(attrs)
        self.image_shape = tuple(image_shape) if image_shape is not None else None
        self.compression = None if compression == "none" else compression
        self.flush_every = max(1, int(flush_every))
        self.flush_s = float(flush_s)
        self._last_hand_over = Clock.wall()
        self.with_gripper = with_gripper
        self.with_trigger = with_trigger
        self.frames_per_write = frames_per_write
        cols = dict(_COLUMNS)
        if with_gripper:
            cols.update(_GRIPPER_COLUMNS)
        if with_trigger:
            cols.update(_TRIGGER_COLUMNS)
        self._cols = cols
        self._chunk = self._new_chunk()
        self.appended = 0
        self._chunk_bytes = _chunk_nbytes(self._chunk)
        limit = self.MAX_BACKLOG_BYTES if max_backlog_bytes is None else int(max_backlog_bytes)
        self.max_backlog_bytes = max(limit, 4 * self._chunk_bytes)
        # Each counter is written by one thread only (queued: the producer, written: the writer).
        self._queued_chunks = self._written_chunks = 0
        self._queued_bytes = self._written_bytes = 0
        self.behind: str | None = None     # set once the backlog bound is exceeded
        self.dropped = 0                   # steps not taken after that
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._done = threading.Event()
        self._finished = False
        self.error: BaseException | None = None
        self.steps = 0          # steps written to the file (writer thread)
        self._ds: dict[str, h5py.Dataset] = {}
        self._vfd: int | None = None
        self._thread = threading.Thread(target=self._run, name=f"writer-{self.path.name}", daemon=True)
        self._thread.start()

    def _new_chunk(self) -> _Chunk:
        return _Chunk(self._cols, self.flush_every, self.image_shape)

    # -- producer side (event loop) -------------------------------------------
    def append(self, rec: StepRecord) -> None:
        if self._finished:
            raise EpisodeWriteError(f"{self.path.name}: append after finish")
        if self.behind is not None:
            self.dropped += 1           # the trial ends at the loop's next check; nothing grows
            return
        self._chunk.add(rec)
        self.appended += 1
        if self._chunk.full or Clock.wall() - self._last_hand_over >= self.flush_s:
            self._hand_over()

    def add_scale(self, times: Sequence[float], grams: Sequence[float], stable: Sequence[bool]) -> None:
        t, g, s = self._chunk.scale
        t.extend(times)
        g.extend(grams)
        s.extend(stable)

    def add_pressure(self, times: Sequence[float], pascal: Sequence[float]) -> None:
        t, p = self._chunk.bottle
        t.extend(times)
        p.extend(pascal)

    def _hand_over(self) -> None:
        self._last_hand_over = Clock.wall()
        if self.behind is not None:
            self._chunk = self._new_chunk()
            return
        behind = self._queued_chunks - self._written_chunks
        if behind > 0 and self._queued_bytes - self._written_bytes + self._chunk_bytes > self.max_backlog_bytes:
            # Never block the event loop, never grow without bound: the writer has failed.
            self.behind = f"the writer cannot keep up: {behind} chunks behind"
            self._chunk = self._new_chunk()
            return
        self._queued_chunks += 1
        self._queued_bytes += self._chunk_bytes
        self._q.put(("chunk", self._chunk))
        self._chunk = self._new_chunk()

    def finish(self, stop_reason: str, complete: bool, t_origin: float = 0.0, **attrs: Any) -> None:
        """Close the trial.  Records carry raw clock times; ``t_origin`` (the clock
        time regulation started) is subtracted from every time dataset."""
        if stop_reason not in STOP_REASONS:
            raise ValueError(f"unknown stop reason {stop_reason!r}")
        if self._finished:
            return
        self._finished = True
        self._hand_over()
        if self.behind is not None:
            attrs = {**attrs, "writer_behind": self.behind}
        self._q.put(("finish", (stop_reason, bool(complete), float(t_origin), attrs)))

    def wait(self, timeout: float | None = 60.0) -> Path:
        if not self._done.wait(timeout):
            raise EpisodeWriteError(f"writer for {self.path.name} did not finish in {timeout} s")
        self._thread.join(timeout=5.0)
        if self.error is not None:
            raise EpisodeWriteError(f"{self.path.name} could not be written: {describe_os_error(self.error)}") \
                from self.error
        return self.path

    @property
    def failed(self) -> bool:
        """True once the writer thread has given up (disk full, I/O error, permission) or
        cannot keep up (its backlog bound was exceeded)."""
        return self.error is not None or self.behind is not None

    @property
    def failure(self) -> str:
        """One line: why the writer failed ("" while it has not)."""
        if self.error is not None:
            return f"the trial file could not be written ({describe_os_error(self.error)})"
        return self.behind or ""

    def abort(self) -> None:
        """Stop the writer thread without finishing the file (used when the trial is lost anyway)."""
        if not self._finished:
            self._finished = True
            self._q.put(("abort", None))

    @property
    def done(self) -> bool:
        return self._done.is_set()

    # -- writer thread --------------------------------------------------------
    def _run(self) -> None:
        f = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Not libver "latest": its superblock marks the file open-for-write until it is
            # closed, and a file whose writer was killed then opens nowhere (h5clear needed).
            # From v1.8 formats up, a killed writer's file reads back to its last flush.
            # locking=False: one writer per dataset folder is our own lock's job
            # (squeezelab.dataset); HDF5's flock would be inherited by any child process
            # forked while the file is open and outlive the writer, so that the finished
            # file then fails to open ("unable to lock file").
            f = h5py.File(self.tmp, "w", libver=("v108", "latest"), locking=False)
            self._vfd = _vfd_handle(f)      # kept: a failed close can leave f.id invalid, the fd open
            self._init_file(f)
            f.flush()           # from here on, a killed run leaves a file the next start can read
            while True:
                kind, item = self._q.get()
                if kind == "chunk":
                    self._write_chunk(item)
                    f.flush()
                    self._written_bytes += self._chunk_bytes
                    self._written_chunks += 1
                elif kind == "abort":
                    f.close()
                    f = None
                    self.tmp.unlink(missing_ok=True)
                    return
                elif kind == "finish":
                    stop_reason, complete, t_origin, attrs = item
                    f.flush()           # a full disk fails here, while the file is whole in the library
                    self._ds.clear()
                    f.close()           # the .partial is not written again (but on a full disk)
                    f = None
                    finish_and_publish(self.tmp, self.path, t_origin=t_origin,
                                       attrs={**attrs, "stop_reason": stop_reason, "complete": complete})
                    return
        except BaseException as e:  # noqa: BLE001 - reported through wait()
            self.error = e
            if f is not None:
                # The file is dropped anyway (below).  On a full disk HDF5 cannot write what
                # it still holds (metadata, cached chunks): its close fails, the file stays
                # open in the library and the interpreter segfaults at exit (rc 139).  So
                # its last writes go to /dev/null (through the descriptor noted at the open:
                # a close that failed half-way leaves f.id invalid), the datasets' own ids
                # are dropped first, and the close succeeds.
                _discard_fd(self._vfd)          # first: dropping a dataset's id may write too
                self._ds.clear()
                abandon(f, self._vfd)
            # A file that could not be written whole is not kept half-written: the
            # trial is reported lost (by the protocol), never left as a stray temp file.
            if not isinstance(e, FileExistsError):
                for p in (self.finishing, self.tmp):
                    try:
                        p.unlink(missing_ok=True)
                    except OSError:
                        pass
            # Whatever was still queued is dropped (the producer sees ``failed``).
        finally:
            self._done.set()

    def _init_file(self, f: h5py.File) -> None:
        root = f
        for k, v in self.attrs.items():
            root.attrs[k] = _attr(v)
        root.attrs["schema_version"] = SCHEMA_VERSION
        root.attrs["software_version"] = __version__
        root.attrs["complete"] = False
        root.attrs["stop_reason"] = "interrupted"
        root.attrs["qpos_names"] = json.dumps(QPOS_NAMES)
        root.attrs["age_names"] = json.dumps(AGE_NAMES)
        for name, (dtype, shape, _) in self._cols.items():
            self._ds[name] = f.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
                                              chunks=(256,) + shape)
        if self.image_shape is not None:
            h, w = self.image_shape
            self._ds[IMAGES] = f.create_dataset(IMAGES, shape=(0, h, w, 3), maxshape=(None, h, w, 3),
                                                dtype=np.uint8, chunks=(1, h, w, 3), compression=self.compression)
            root.attrs["image_height"] = h
            root.attrs["image_width"] = w
        for name, dtype in ((SCALE_TIME, np.float64), (SCALE_WEIGHT, np.float64), (SCALE_STABLE, np.bool_),
                            (BOTTLE_TIME, np.float64), (BOTTLE_PRESSURE, np.float64)):
            self._ds[name] = f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(1024,))

    def _write_chunk(self, c: _Chunk) -> None:
        n = c.n
        if n:
            n0, n1 = self.steps, self.steps + n
            for name, arr in c.data.items():
                ds = self._ds[name]
                ds.resize((n1,) + arr.shape[1:])
                ds[n0:n1] = arr[:n]
            if c.images is not None:
                ds = self._ds[IMAGES]
                ds.resize((n1,) + c.images.shape[1:])
                step = self.frames_per_write or n
                for i in range(0, n, step):
                    j = min(n, i + step)
                    ds[n0 + i:n0 + j] = c.images[i:j]
            self.steps = n1
        self._append_rows((SCALE_TIME, SCALE_WEIGHT, SCALE_STABLE), c.scale)
        self._append_rows((BOTTLE_TIME, BOTTLE_PRESSURE), c.bottle)

    def _append_rows(self, names: Sequence[str], cols: Sequence[list]) -> None:
        if not cols[0]:
            return
        ds0 = self._ds[names[0]]
        n0 = ds0.shape[0]
        n1 = n0 + len(cols[0])
        for name, vals in zip(names, cols):
            ds = self._ds[name]
            ds.resize((n1,))
            ds[n0:n1] = np.asarray(vals, dtype=ds.dtype)


def _vfd_handle(f: h5py.File) -> int | None:
    """The operating system's descriptor of an open HDF5 file (sec2 driver), or None."""
    try:
        fd = f.id.get_vfd_handle()
    except Exception:  # noqa: BLE001 - not a plain file descriptor
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


_discard_fd = redirect_to_devnull     # what HDF5 still writes through the descriptor is dropped


def discard_writes(f: h5py.File) -> None:
    """Point the descriptor of ``f`` (sec2 driver) at /dev/null: what HDF5 still writes is
    dropped, so that a file whose close would fail (a full disk) closes.  Without it the file
    stays open in the library and the interpreter segfaults at exit (rc 139)."""
    _discard_fd(_vfd_handle(f))


_discard_writes = discard_writes


def abandon(f: h5py.File, fd: int | None) -> None:
    """Close ``f`` after a failed write: its last writes go to /dev/null through ``fd`` (noted
    at the open: a close that failed half-way leaves ``f.id`` invalid but the file open in the
    library), so the close succeeds and the interpreter does not crash at exit."""
    _discard_fd(fd)
    try:
        f.close()
    except Exception:  # noqa: BLE001 - nothing more can be done with it
        pass


@contextlib.contextmanager
def h5_writing(path: str | Path, mode: str, **kw: Any) -> Iterator[h5py.File]:
    """An HDF5 file opened for writing, flushed and closed at the end of the block; when a
    write, the flush or the close fails (a full disk) it is :func:`abandon`-ed and the error
    goes on.  ``locking=False``: one writer per output is the output lock's job."""
    f = h5py.File(path, mode, locking=False, **kw)
    fd = _vfd_handle(f)
    try:
        yield f
        f.flush()
    except BaseException:
        abandon(f, fd)
        raise
    try:
        f.close()
    except Exception:
        abandon(f, fd)
        raise


def _rename_no_replace(src: Path, dst: Path) -> None:
    """Put a finished file under its final name -- never over an existing file."""
    os.link(src, dst)           # FileExistsError if dst exists: nothing is replaced
    os.unlink(src)


def _chunk_nbytes(c: _Chunk) -> int:
    n = sum(a.nbytes for a in c.data.values())
    return n + (c.images.nbytes if c.images is not None else 0)


def describe_os_error(e: BaseException) -> str:
    """One line for an I/O failure: 'no space left on device', 'permission denied', ..."""
    if isinstance(e, FileExistsError):
        return f"{getattr(e, 'filename2', None) or e.filename or 'the file'} already exists (not replaced)"
    if isinstance(e, OSError) and e.strerror and e.errno is not None and "errno =" not in e.strerror.lower():
        return e.strerror.lower()
    text = str(e).splitlines()[0] if str(e) else type(e).__name__
    low = str(e).lower()        # HDF5 puts the errno on a later line than its own words
    for key, msg in (("no space", "no space left on device"), ("errno = 28", "no space left on device"),
                     ("permission", "permission denied"), ("errno = 5", "input/output error")):
        if key in low:
            return msg
    return text[:160]


def _attr(v: Any) -> Any:
    if v is None:
        return "null"
    if isinstance(v, (dict, list, tuple)):
        return json.dumps(v)
    if isinstance(v, Path):
        return str(v)
    return v


# ---------------------------------------------------------------------------
# Finishing: one function for the writer and for recovery
# ---------------------------------------------------------------------------


def partial_path(final: str | Path) -> Path:
    """Where a trial is written while it runs: ``.episode_0007.hdf5.partial``."""
    final = Path(final)
    return final.with_name("." + final.name + ".partial")


def finishing_path(final: str | Path) -> Path:
    """Where the finished trial is built before it is linked: ``.episode_0007.hdf5.finishing``."""
    final = Path(final)
    return final.with_name("." + final.name + ".finishing")


class TrialDataMissing(EpisodeWriteError):
    """A ``.partial`` without a single whole step: there is no trial to finish."""


def infer_origin(phase: np.ndarray | None, scheduled: np.ndarray | None, time: np.ndarray) -> float:
    """The clock time regulation started, from the steps alone: the first regulate step's
    deadline (no regulate step: the last step's time)."""
    if phase is not None and scheduled is not None:
        reg = np.flatnonzero(np.asarray(phase) == PHASE_REGULATE)
        if len(reg) and len(scheduled) > reg[0] and math.isfinite(float(scheduled[reg[0]])):
            return float(scheduled[reg[0]])
    return float(time[-1])


def _decoded_attrs(f: h5py.File) -> dict[str, Any]:
    return {k: _decode_attr(v) for k, v in f.attrs.items()}


def finish_trial_file(src: str | Path, dst: str | Path, *, t_origin: float | None,
                      attrs: dict[str, Any], need_steps: bool = False,
                      stream_margin: float = STREAM_MARGIN_S) -> dict[str, Any]:
    """Write the finished trial ``dst`` from a writer's ``src`` (never modified).

    ``src`` holds raw clock times.  ``dst`` gets every dataset of ``src``, the per-step
    ones cut to the number of steps every one of them holds, each stream's columns cut
    to one length and to the samples inside the steps' span (± ``stream_margin``),
    the time columns shifted by ``t_origin`` (None or not finite: inferred from the
    steps, as for a trial whose writer died); then ``attrs``, ``t_origin``,
    ``time_shifted``, ``duration_s``, what was cut (:data:`RECOVERY_CUT`) and, last,
    ``finalised``.  ``dst`` is written from scratch each time: a run killed while
    writing it leaves a file without ``finalised``, which is deleted and written again.

    Returns the finished file's decoded attributes (without ``config``) and ``steps``.
    Raises :class:`TrialDataMissing` when ``src`` holds no trial (with ``need_steps``,
    recovery's case: no whole step either), OSError/KeyError/
    ValueError/RuntimeError for what HDF5 cannot read or write."""
    src, dst = Path(src), Path(dst)
    dst.unlink(missing_ok=True)
    with h5py.File(src, "r", locking=False) as f:
        if TIME not in f or (need_steps and "agent" not in f.attrs):
            raise TrialDataMissing("no trial data in it")
        # A writer killed in its in-place shift: each column is taken where it stands
        # (never shifted twice); the file itself is not touched.
        src_of, done_origin = _time_sources(f)
        lengths = {name: int((src_of[name] if name in src_of else f[name]).shape[0]) for name in PER_STEP
                   if name in src_of or (name in f and isinstance(f[name], h5py.Dataset) and f[name].ndim >= 1)}
        n = min(lengths.values())
        if n == 0 and need_steps:
            raise TrialDataMissing("no step was written before the run died")
        t_raw = np.asarray(src_of[TIME][:n], dtype=np.float64)
        if done_origin is not None:
            t_origin, delta = done_origin, 0.0
        else:
            if t_origin is None or not math.isfinite(t_origin):
                ph = f[PHASE][:n] if PHASE in f else None
                sch = src_of[TIMING_SCHEDULED][:n] if TIMING_SCHEDULED in src_of else None
                t_origin = infer_origin(ph, sch, t_raw) if n else 0.0
            t_origin = delta = float(t_origin)
        t = t_raw - delta
        cut = {name: [k, n] for name, k in lengths.items() if k != n}
        lo_t, hi_t = (float(t[0]) - stream_margin, float(t[-1]) + stream_margin) if n else (-math.inf, math.inf)
        streams: dict[str, np.ndarray] = {}
        for cols in STREAMS.values():
            present = [c for c in cols if c in src_of or c in f]
            if not present:
                continue
            m = min(int((src_of[c] if c in src_of else f[c]).shape[0]) for c in present)
            lo, hi = 0, m
            if cols[0] in src_of and m:
                st = np.asarray(src_of[cols[0]][:m], dtype=np.float64) - delta
                inside = np.flatnonzero((st >= lo_t) & (st <= hi_t))
                lo, hi = (int(inside[0]), int(inside[-1]) + 1) if len(inside) else (0, 0)
            for c in present:
                k = int((src_of[c] if c in src_of else f[c]).shape[0])
                if (lo, hi) != (0, k):
                    cut[c] = [k, hi - lo]
                streams[c] = src_of[c][lo:hi] - delta if c == cols[0] else f[c][lo:hi]
        shifted = {TIME: t}
        for name in (TIMING_SCHEDULED, TIMING_ACTUAL):
            if name in src_of:
                shifted[name] = np.asarray(src_of[name][:n], dtype=np.float64) - delta
        names: list[str] = []
        f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset)
                     and not name.startswith(_SHIFT_GROUP + "/") else None)
        names += [name for name in src_of if name not in names]     # moved out, not yet back
        with h5_writing(dst, "w", libver=("v108", "latest")) as g:
            for k, v in f.attrs.items():
                g.attrs[k] = v
            for name in names:
                ds = src_of[name] if name in src_of else f[name]
                parent = name.rpartition("/")[0]
                if parent:
                    g.require_group(parent)
                if name in shifted or name in streams:
                    data = shifted.get(name, streams.get(name))
                    g.create_dataset(name, data=np.asarray(data, dtype=ds.dtype), maxshape=(None,) + ds.shape[1:],
                                     chunks=ds.chunks if ds.chunks else True, compression=ds.compression)
                    continue
                f.copy(ds, g, name=name)        # raw chunks: images are not decompressed
                if name in lengths and lengths[name] != n:
                    out = g[name]
                    if out.chunks is not None:
                        out.resize((n,) + out.shape[1:])
                    else:
                        del g[name]
                        g.create_dataset(name, data=ds[:n])
            for k, v in attrs.items():
                g.attrs[k] = _attr(v)
            for k in (SHIFT_PENDING, FINALISED, RECOVERY_CUT):
                if k in g.attrs:
                    del g.attrs[k]
            g.attrs["t_origin"] = t_origin
            g.attrs[TIME_SHIFTED] = True
            g.attrs["duration_s"] = float(t[-1]) if n and t[-1] > 0 else 0.0
            if cut:
                g.attrs[RECOVERY_CUT] = json.dumps(cut)
            g.flush()
            g.attrs[FINALISED] = True       # last: a file with it is whole
            g.flush()
            out_attrs = {k: v for k, v in _decoded_attrs(g).items() if k != "config"}
    _fsync(dst)
    return {"attrs": out_attrs, "steps": n, "cut": cut}


_SHIFT_GROUP = "_shift"


def _flat(name: str) -> str:
    return name.replace("/", "__")


def _time_sources(f: h5py.File) -> tuple[dict[str, h5py.Dataset], float | None]:
    """Each time column's dataset as it stands, and the origin it is already shifted by
    (None: raw), for a file an in-place shift may have been killed in.  Before
    ``shift_pending`` the columns are raw (a ``_shift/`` group is a stale scratch);
    with it, a column still in ``_shift/`` is there shifted (its original is raw), one
    not there any more was moved into place; with ``time_shifted`` all are shifted."""
    a = f.attrs
    src = {name: f[name] for name in _TIME_COLUMNS if name in f}
    if SHIFT_PENDING in a:
        if _SHIFT_GROUP in f:
            g = f[_SHIFT_GROUP]
            for name in _TIME_COLUMNS:
                if _flat(name) in g:
                    src[name] = g[_flat(name)]
        return src, float(a[SHIFT_PENDING])
    if TIME_SHIFTED in a:
        return src, float(a.get("t_origin", 0.0))
    return src, None


def shift_in_place(f: h5py.File, t_origin: float) -> float:
    """Subtract ``t_origin`` from every time column of ``f`` (open r+) once, restartably.

    (a) unless ``shift_pending`` is set: every shifted column is written to
    ``_shift/<flattened name>`` (a stale ``_shift`` deleted first), flushed, then
    ``shift_pending = t_origin`` is set and flushed; (b) each column still in
    ``_shift`` replaces its original (delete the original, move the shifted one into
    its place, flush); (c) ``_shift`` is deleted, ``t_origin`` and ``time_shifted``
    set, ``shift_pending`` deleted, flushed.  ``time_shifted`` present: never shifted
    again; ``shift_pending`` present: goes on at (b) with its value.  A run killed at
    any point leaves a state this completes to the same file.  Returns the origin."""
    a = f.attrs
    if TIME_SHIFTED in a and SHIFT_PENDING not in a:
        return float(a.get("t_origin", 0.0))
    if SHIFT_PENDING not in a:
        if _SHIFT_GROUP in f:
            del f[_SHIFT_GROUP]
        g = f.create_group(_SHIFT_GROUP)
        made = []
        for name in _TIME_COLUMNS:
            if name in f:
                ds = f[name]
                made.append(g.create_dataset(_flat(name), data=np.asarray(ds[...], dtype=ds.dtype) - t_origin,
                                             maxshape=(None,) + ds.shape[1:], chunks=ds.chunks if ds.chunks else True))
        # The new datasets are held open until this flush: a dataset dropped earlier writes its
        # header when its id is released, and h5py only prints a failure there (a full disk)
        # -- the next HDF5 call on the damaged file then crashes the process.  Written by the
        # flush, a failure is an exception, and the file is abandoned (h5_writing).
        f.flush()
        del made, g
        a[SHIFT_PENDING] = float(t_origin)
        f.flush()
    origin = float(a[SHIFT_PENDING])
    if _SHIFT_GROUP in f:
        for flat in list(f[_SHIFT_GROUP].keys()):
            name = flat.replace("__", "/")
            if name in f:
                del f[name]
            parent = name.rpartition("/")[0]
            if parent:
                f.require_group(parent)
            f.move(f"{_SHIFT_GROUP}/{flat}", name)
            f.flush()
        del f[_SHIFT_GROUP]
    a["t_origin"] = origin
    a[TIME_SHIFTED] = True
    del a[SHIFT_PENDING]
    f.flush()
    return origin


def finish_in_place(path: str | Path, *, t_origin: float | None, attrs: dict[str, Any],
                    need_steps: bool = False, stream_margin: float = STREAM_MARGIN_S) -> dict[str, Any]:
    """Finish ``path`` itself (the writer's way, and recovery's on a full disk: no room
    for a second copy of the trial is needed, only for the time columns).  Restartable
    at every step: the shift is :func:`shift_in_place`'s; the cut is recorded in
    :data:`RECOVERY_CUT` before anything is cut (a restart cuts the same); then the
    attributes and, last, ``finalised``.  Stream samples are cut at their end only."""
    with h5_writing(path, "r+") as f:
        return _finish_open_file(f, t_origin=t_origin, attrs=attrs, need_steps=need_steps,
                                 stream_margin=stream_margin)


def _finish_open_file(f: h5py.File, *, t_origin: float | None, attrs: dict[str, Any], need_steps: bool,
                      stream_margin: float) -> dict[str, Any]:
    if TIME not in f or (need_steps and "agent" not in f.attrs):
        raise TrialDataMissing("no trial data in it")
    if SHIFT_PENDING in f.attrs:
        shift_in_place(f, 0.0)              # a shift a killed run started: complete it first
    lengths = {name: int(f[name].shape[0]) for name in PER_STEP
               if name in f and isinstance(f[name], h5py.Dataset) and f[name].ndim >= 1}
    n = min(lengths.values())
    if n == 0 and need_steps:
        raise TrialDataMissing("no step was written before the run died")
    if TIME_SHIFTED not in f.attrs and (t_origin is None or not math.isfinite(t_origin)):
        t_origin = infer_origin(f[PHASE][:n] if PHASE in f else None,
                                f[TIMING_SCHEDULED][:n] if TIMING_SCHEDULED in f else None,
                                f[TIME][:n]) if n else 0.0
    origin = shift_in_place(f, float(t_origin) if t_origin is not None and math.isfinite(t_origin) else 0.0)
    t = np.asarray(f[TIME][:n], dtype=np.float64)
    if RECOVERY_CUT in f.attrs:
        cut = {k: list(v) for k, v in json.loads(f.attrs[RECOVERY_CUT]).items()}
    else:
        cut = {name: [k, n] for name, k in lengths.items() if k != n}
        hi_t = float(t[-1]) + stream_margin if n else math.inf
        for cols in STREAMS.values():
            present = [c for c in cols if c in f]
            if not present:
                continue
            m = min(int(f[c].shape[0]) for c in present)
            if cols[0] in f and m:
                st = f[cols[0]][:m]
                m = int(np.searchsorted(np.maximum.accumulate(st), hi_t, side="right"))
            for c in present:
                if int(f[c].shape[0]) != m:
                    cut[c] = [int(f[c].shape[0]), m]
        if cut:
            f.attrs[RECOVERY_CUT] = json.dumps(cut)
            f.flush()
    for name, (_, rows) in cut.items():
        if name in f and f[name].shape[0] > rows:
            f[name].resize((rows,) + f[name].shape[1:])
    for k, v in attrs.items():
        f.attrs[k] = _attr(v)
    f.attrs["t_origin"] = origin
    f.attrs["duration_s"] = float(t[-1]) if n and t[-1] > 0 else 0.0
    f.flush()
    f.attrs[FINALISED] = True
    f.flush()
    out_attrs = {k: v for k, v in _decoded_attrs(f).items() if k != "config"}
    return {"attrs": out_attrs, "steps": n, "cut": cut}


def no_space(e: BaseException) -> bool:
    """An error that means the disk (or quota) is full."""
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return describe_os_error(e) == "no space left on device"


def finish_and_publish(partial: Path, final: Path, *, t_origin: float | None, attrs: dict[str, Any],
                       copy: bool = False, need_steps: bool = False,
                       stream_margin: float = STREAM_MARGIN_S) -> dict[str, Any]:
    """Finish ``partial`` and put it under ``final`` (never over an existing file).

    The writer (``copy=False``) finishes its own file in place (:func:`finish_in_place`:
    restartable) and links it.  Recovery (``copy=True``) never edits what it found: it
    writes the finished trial as a new file (:func:`finish_trial_file`) and links that,
    so a recovery killed anywhere is simply done again; on a full disk it finishes in
    place instead.  Either way a run killed at any step leaves a state
    :meth:`squeezelab.dataset.Dataset.open` completes."""
    if os.path.lexists(final):
        raise FileExistsError(errno.EEXIST, "exists", str(final))
    if copy:
        finishing = finishing_path(final)
        try:
            info = finish_trial_file(partial, finishing, t_origin=t_origin, attrs=attrs, need_steps=need_steps,
                                     stream_margin=stream_margin)
        except (OSError, RuntimeError) as e:
            finishing.unlink(missing_ok=True)
            if not no_space(e):
                raise
        else:
            publish_finished(finishing, partial, final)
            return info
    info = finish_in_place(partial, t_origin=t_origin, attrs=attrs, need_steps=need_steps,
                           stream_margin=stream_margin)
    _fsync(partial)
    _rename_no_replace(partial, final)
    return info


def _fsync(p: Path) -> None:
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def publish_finished(finishing: Path, partial: Path, final: Path) -> None:
    """Put the finished file under its final name (never over an existing one), then drop
    the writer's ``.partial`` and the ``.finishing`` name.  Each step leaves a state the
    next start completes: ``final`` and ``finishing`` are one file until the last unlink."""
    try:
        os.link(finishing, final)       # FileExistsError if final exists: nothing is replaced
    except FileExistsError:
        finishing.unlink(missing_ok=True)
        raise
    partial.unlink(missing_ok=True)
    finishing.unlink(missing_ok=True)


def is_finalised(path: str | Path) -> bool:
    """True for a whole finished trial file (``finalised`` set, and it passes :func:`check_trial_file`)."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            if not bool(f.attrs.get(FINALISED, False)):
                return False
            check_trial_file(f, path)
            return True
    except (OSError, KeyError, ValueError, RuntimeError, TypeError):
        return False


# ---------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------


class EpisodeError(ValueError):
    """A file that is not a readable trial; the message names the path and the reason."""


@dataclass
class Episode:
    path: Path
    attrs: dict[str, Any]
    time: np.ndarray
    pressure: np.ndarray
    scale_time: np.ndarray
    scale_weight: np.ndarray
    phase: np.ndarray | None = None
    qpos: np.ndarray | None = None
    action: np.ndarray | None = None
    images: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return bool(self.attrs.get("complete", False))

    @property
    def agent(self) -> str:
        return str(self.attrs.get("agent", "?"))

    @property
    def stop_reason(self) -> str:
        return str(self.attrs.get("stop_reason", "?"))

    def regulating(self) -> np.ndarray:
        """Mask of the steps after regulation started (``/time >= 0``)."""
        return self.time >= 0.0


def _decode_attr(v: Any) -> Any:
    if isinstance(v, bytes):
        v = v.decode("utf-8", "replace")
    if isinstance(v, np.generic):
        v = v.item()
    return v


def read_attrs(f: h5py.File, names: Iterable[str] | None = None) -> dict[str, Any]:
    """The root attributes, decoded; only ``names`` (those present) when given."""
    if names is None:
        return {k: _decode_attr(v) for k, v in f.attrs.items()}
    a = f.attrs
    return {k: _decode_attr(a[k]) for k in dict.fromkeys(names) if k in a}


def open_episode(path: str | Path) -> h5py.File:
    """Open a trial file read-only, with a clear error for anything that is not one."""
    path = Path(path)
    try:
        f = h5py.File(path, "r", locking=False)   # finished files are never written again
    except FileNotFoundError:
        raise EpisodeError(f"{path}: no such file") from None
    except OSError as e:
        msg = str(e)
        reason = "not an HDF5 file" if "file signature not found" in msg \
            else "truncated or corrupt HDF5 file" if "truncated" in msg or "signature" in msg.lower() \
            else f"unreadable ({msg.splitlines()[0]})"
        raise EpisodeError(f"{path}: {reason}") from None
    return f


def _need(f: h5py.File, name: str, path: Path) -> h5py.Dataset:
    try:                    # one lookup, not `in` then `[]`: it shows when reading many files
        obj = f[name]
    except KeyError:
        raise EpisodeError(f"{path}: missing /{name}") from None
    if not isinstance(obj, h5py.Dataset):
        raise EpisodeError(f"{path}: /{name} is not a dataset")
    return obj


def _dataset_index(f: h5py.File) -> dict[str, Any]:
    """Every dataset of ``f`` by name, as low-level ids (a tenth of the cost of looking
    up each expected name through h5py's high-level API, present or not)."""
    out: dict[str, Any] = {}

    def walk(gid: Any, prefix: str) -> None:
        for raw in gid:
            obj = h5py.h5o.open(gid, raw)
            name = prefix + raw.decode("utf-8", "replace")
            if isinstance(obj, h5py.h5d.DatasetID):
                out[name] = obj
            elif isinstance(obj, h5py.h5g.GroupID):
                walk(obj, name + "/")

    walk(f.id, "")
    return out


def _times(ds: Any, name: str, path: Path) -> np.ndarray:
    if ds.dtype.kind not in "fiu":
        raise EpisodeError(f"{path}: /{name} is not numeric (stored as {ds.dtype})")
    if len(ds.shape) != 1:
        raise EpisodeError(f"{path}: /{name} has shape {ds.shape}, not one value per row")
    t = np.empty(ds.shape, np.float64)
    if t.size:
        ds.read(h5py.h5s.ALL, h5py.h5s.ALL, t)
    if not np.isfinite(t).all():
        raise EpisodeError(f"{path}: /{name} holds {int((~np.isfinite(t)).sum())} non-finite value(s)")
    return t


def check_trial_file(f: h5py.File, path: str | Path) -> None:
    """Refuse (:class:`EpisodeError`, path + reason) a trial file that is not consistent.

    Checked: the required attributes and datasets are there; every per-step dataset
    present (:data:`PER_STEP`) has as many rows as ``/time``; ``/time`` is numeric,
    finite and non-decreasing; no in-place shift was left half done (``shift_pending``);
    each stream's columns (:data:`STREAMS`) have one length, and its times are numeric,
    finite and inside the steps' span (± :data:`STREAM_MARGIN_S`).  Cheap (about a
    millisecond): shapes, four attributes, ``/time`` and the streams' times; no image
    is read.  Manual trials (no gripper, no camera) pass: absent per-step datasets are
    not required."""
    path = Path(path)
    try:
        a = f.attrs
        missing = [k for k in ("agent", "complete", "schema_version") if k not in a]
        if missing:
            raise EpisodeError(f"{path}: missing attribute(s) {', '.join(missing)}")
        if SHIFT_PENDING in a:
            raise EpisodeError(f"{path}: its time shift was left half done (shift_pending); "
                               f"recovery did not finish this file")
        ds = _dataset_index(f)
        for name in REQUIRED_DATASETS:
            if name not in ds:
                kind = "is not a dataset" if name in f else "missing"
                raise EpisodeError(f"{path}: /{name} {kind}" if kind != "missing" else f"{path}: missing /{name}")
        t = _times(ds[TIME], TIME, path)
        steps = len(t)
        for name in PER_STEP:
            d = ds.get(name)
            if d is None:
                continue
            k = d.shape[0] if len(d.shape) else None
            if k != steps:
                raise EpisodeError(f"{path}: /{name} has {'no' if k is None else k} rows for {steps} steps "
                                   f"(/{TIME}): the per-step datasets do not match")
        if steps > 1 and (np.diff(t) < 0).any():
            i = int(np.flatnonzero(np.diff(t) < 0)[0])
            raise EpisodeError(f"{path}: /{TIME} goes backwards at step {i + 1} ({t[i]:.6g} -> {t[i + 1]:.6g} s)")
        for cols in STREAMS.values():
            rows = {c: (ds[c].shape[0] if len(ds[c].shape) else -1) if c in ds else None for c in cols}
            present = {c: k for c, k in rows.items() if k is not None}
            if not present:
                continue
            if len(present) != len(cols) or len(set(present.values())) != 1:
                raise EpisodeError(f"{path}: the stream columns " + ", ".join(
                    f"/{c} ({'missing' if k is None else f'{k} rows'})" for c, k in rows.items())
                    + " do not match")
            st = _times(ds[cols[0]], cols[0], path)
            if len(st) and steps:
                lo, hi = float(t[0]) - STREAM_MARGIN_S, float(t[-1]) + STREAM_MARGIN_S
                if st.min() < lo or st.max() > hi:
                    raise EpisodeError(
                        f"{path}: /{cols[0]} spans {st.min():.3f}..{st.max():.3f} s, outside the steps' "
                        f"{t[0]:.3f}..{t[-1]:.3f} s (time columns shifted differently?)")
    except EpisodeError:
        raise
    except (OSError, RuntimeError, KeyError, TypeError, ValueError) as e:
        raise EpisodeError(f"{path}: unreadable data ({str(e).splitlines()[0] if str(e) else type(e).__name__})") \
            from None


def read_episode(
    path: str | Path,
    *,
    images: bool = False,
    gripper: bool = True,
    extra: Iterable[str] = (),
    attrs: Iterable[str] | None = None,
    phase: bool = True,
) -> Episode:
    """Read one trial.  Only pressure, time and scale are required; ``images``
    and ``gripper`` data are read when asked for and present.

    ``attrs`` limits the root attributes read to those names (plus the required
    ``agent``, ``complete``, ``schema_version``); ``phase=False`` skips ``/phase``.
    Both exist for readers of many files (``squeezelab score``): each attribute
    read costs about a tenth of a millisecond.

    Raises :class:`EpisodeError` (path + reason) for anything malformed or
    inconsistent (:func:`check_trial_file`).
    """
    path = Path(path)
    f = open_episode(path)
    try:
        check_trial_file(f, path)
        wanted = None if attrs is None else ("agent", "complete", "schema_version", *attrs)
        attrs = read_attrs(f, wanted)
        try:
            t = np.asarray(_need(f, TIME, path)[...], dtype=np.float64)
            p = np.asarray(_need(f, PRESSURE, path)[...], dtype=np.float64)
            st = np.asarray(_need(f, SCALE_TIME, path)[...], dtype=np.float64) if SCALE_TIME in f else np.zeros(0)
            sw = np.asarray(_need(f, SCALE_WEIGHT, path)[...], dtype=np.float64) if SCALE_WEIGHT in f else np.zeros(0)
        except (OSError, RuntimeError, KeyError) as e:
            raise EpisodeError(f"{path}: unreadable data ({e})") from None
        if t.ndim != 1 or p.shape != t.shape:
            raise EpisodeError(f"{path}: /{TIME} {t.shape} and /{PRESSURE} {p.shape} do not match")
        if st.shape != sw.shape:
            raise EpisodeError(f"{path}: /{SCALE_TIME} and /{SCALE_WEIGHT} lengths differ")
        ep = Episode(path=path, attrs=attrs, time=t, pressure=p, scale_time=st, scale_weight=sw)
        if phase and PHASE in f:
            ep.phase = f[PHASE][...]
        if gripper and QPOS in f and ACTION in f:
            ep.qpos = np.asarray(f[QPOS][...], dtype=np.float32)
            ep.action = np.asarray(f[ACTION][...], dtype=np.float32)
            if ep.qpos.shape != (len(t), STATE_DIM) or ep.action.shape != (len(t), 1):
                raise EpisodeError(
                    f"{path}: /{QPOS} {ep.qpos.shape} or /{ACTION} {ep.action.shape} do not match {len(t)} steps"
                )
        if images and IMAGES in f:
            try:
                ep.images = f[IMAGES][...]
            except (OSError, RuntimeError) as e:
                raise EpisodeError(f"{path}: unreadable /{IMAGES} ({str(e).splitlines()[0]})") from None
        for name in extra:
            if name in f:
                ep.extra[name] = f[name][...]
        return ep
    finally:
        f.close()


# ---------------------------------------------------------------------------
# Dataset manifest
# ---------------------------------------------------------------------------


def _manifest_problem(data: Any) -> str | None:
    """What is wrong with a parsed manifest's structure (None: nothing)."""
    if not isinstance(data, dict):
        return f"not a JSON object but {type(data).__name__}"
    for key in ("runs", "trials"):
        v = data.get(key, [])
        if not isinstance(v, list):
            return f'"{key}" is {type(v).__name__}, not a list'
        if not all(isinstance(x, dict) for x in v):
            return f'"{key}" holds an entry that is not an object'
    if not all(isinstance(t.get("file", ""), str) for t in data.get("trials", [])):
        return 'a trial\'s "file" is not a string'
    return None


def read_manifest(folder: str | Path) -> dict[str, Any]:
    """The folder's manifest (an empty one when there is none yet).

    A damaged manifest (not JSON, or not the structure this module writes) raises
    :class:`EpisodeError` naming it: a reader outside a writer does not repair it.
    The next ``collect``/``eval`` into the folder rebuilds it from the trial files under
    the folder's lock (:meth:`squeezelab.dataset.Dataset.open`); a reader that can do
    without it may use :func:`rebuild_manifest` (in memory, nothing written)."""
    p = Path(folder) / MANIFEST
    if not p.exists():
        return {"schema_version": SCHEMA_VERSION, "created": utc_timestamp(), "runs": [], "trials": []}
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EpisodeError(f"{p}: unreadable manifest ({str(e).splitlines()[0] if str(e) else type(e).__name__}); "
                           f"the next collect into {Path(folder)} rebuilds it from the trial files") from None
    problem = _manifest_problem(data)
    if problem:
        raise EpisodeError(f"{p}: unreadable manifest ({problem}); "
                           f"the next collect into {Path(folder)} rebuilds it from the trial files")
    data.setdefault("runs", [])
    data.setdefault("trials", [])
    return data


def rebuild_manifest(folder: str | Path) -> tuple[dict[str, Any], list[str]]:
    """A manifest built from the trial files alone (in memory), and the files that did not
    read (left out).  Run entries cannot be rebuilt: ``runs`` is empty."""
    folder = Path(folder)
    trials: list[dict[str, Any]] = []
    bad: list[str] = []
    for p in list_episodes(folder):
        try:
            with h5py.File(p, "r", locking=False) as f:
                attrs = {k: _decode_attr(v) for k, v in f.attrs.items() if k != "config"}
                steps = int(f[TIME].shape[0]) if TIME in f else 0
        except (OSError, KeyError, ValueError, RuntimeError) as e:
            bad.append(f"{p.name}: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
            continue
        entry = manifest_entry(p, attrs, steps, None)
        entry["rebuilt"] = True
        if attrs.get("recovered"):
            entry["recovered"] = True
        trials.append(entry)
    data = {"schema_version": SCHEMA_VERSION, "created": utc_timestamp(), "runs": [], "trials": trials,
            "rebuilt": utc_timestamp()}
    return data, bad


def write_manifest(folder: str | Path, data: dict[str, Any]) -> None:
    """Atomic: write a temporary file, then rename over the manifest."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    data["updated"] = utc_timestamp()
    data["software_version"] = __version__
    tmp = folder / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(data, indent=1, sort_keys=False), encoding="utf-8")
    os.replace(tmp, folder / MANIFEST)


def manifest_entry(path: Path, attrs: dict[str, Any], steps: int, sigma: float | None) -> dict[str, Any]:
    return {
        "file": path.name,
        "trial": attrs.get("trial"),
        "bottle": attrs.get("bottle"),
        "trial_in_bottle": attrs.get("trial_in_bottle"),
        "agent": attrs.get("agent"),
        "complete": bool(attrs.get("complete")),
        "stop_reason": attrs.get("stop_reason"),
        "duration_s": round(float(attrs.get("duration_s", 0.0)), 3),
        "steps": steps,
        "sigma_pa": None if sigma is None or not math.isfinite(sigma) else round(sigma, 2),
        "finished": utc_timestamp(),
    }


def dataset_id(folder: str | Path) -> str:
    """A short stable id of a dataset folder's finished trials (names and sizes)."""
    h = hashlib.sha256()
    for p in list_episodes(folder):
        h.update(p.name.encode())
        h.update(str(p.stat().st_size).encode())
    return h.hexdigest()[:12]
