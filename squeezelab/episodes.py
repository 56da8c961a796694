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
temporary name (``.episode_0007.hdf5.partial``) and renamed into place when
finished, so a file with the final name is always whole.  A trial cut short
(Ctrl-C, fault) is still finished, renamed and flagged ``complete = False``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import queue
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import h5py
import numpy as np

from squeezelab import SCHEMA_VERSION, __version__
from squeezelab.clock import Clock, utc_timestamp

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
        int(m.group(1)) for p in Path(folder).glob(".episode_*.hdf5.partial")
        if (m := re.match(r"^\.episode_(\d+)\.hdf5\.partial$", p.name))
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
    """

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
    ) -> None:
        """``frames_per_write``: write images in pieces of this many frames.  h5py
        holds the GIL while it writes (and compresses); on the real-time clock short
        pieces keep each hold well under a control deadline's tolerance."""
        self.path = Path(path)
        self.tmp = self.path.with_name("." + self.path.name + ".partial")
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
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._done = threading.Event()
        self._finished = False
        self.error: BaseException | None = None
        self.steps = 0          # steps written to the file (writer thread)
        self._ds: dict[str, h5py.Dataset] = {}
        self._thread = threading.Thread(target=self._run, name=f"writer-{self.path.name}", daemon=True)
        self._thread.start()

    def _new_chunk(self) -> _Chunk:
        return _Chunk(self._cols, self.flush_every, self.image_shape)

    # -- producer side (event loop) -------------------------------------------
    def append(self, rec: StepRecord) -> None:
        if self._finished:
            raise EpisodeWriteError(f"{self.path.name}: append after finish")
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
        """True once the writer thread has given up (disk full, I/O error, permission)."""
        return self.error is not None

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
            self._init_file(f)
            f.flush()           # from here on, a killed run leaves a file the next start can read
            while True:
                kind, item = self._q.get()
                if kind == "chunk":
                    self._write_chunk(item)
                    f.flush()
                elif kind == "abort":
                    f.close()
                    f = None
                    self.tmp.unlink(missing_ok=True)
                    return
                elif kind == "finish":
                    stop_reason, complete, t_origin, attrs = item
                    self._finalise(f, stop_reason, complete, t_origin, attrs)
                    f.close()
                    f = None
                    _rename_no_replace(self.tmp, self.path)
                    return
        except BaseException as e:  # noqa: BLE001 - reported through wait()
            self.error = e
            if f is not None:
                # The file is dropped anyway (below).  On a full disk HDF5 cannot write what
                # it still holds (metadata, cached chunks): its close fails, the file stays
                # open in the library and the interpreter segfaults at exit (rc 139).  So
                # its last writes go to /dev/null, and the close succeeds.
                _discard_writes(f)
                try:
                    f.close()
                except Exception:  # noqa: BLE001
                    pass
            # A file that could not be written whole is not kept half-written: the
            # trial is reported lost (by the protocol), never left as a stray temp file.
            if not isinstance(e, FileExistsError):
                try:
                    self.tmp.unlink(missing_ok=True)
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

    def _finalise(self, f: h5py.File, stop_reason: str, complete: bool, t_origin: float,
                  attrs: dict[str, Any]) -> None:
        if t_origin:
            for name in _TIME_COLUMNS:
                if name in f and f[name].shape[0]:
                    f[name][...] = f[name][...] - t_origin
        f.attrs["t_origin"] = t_origin
        for k, v in attrs.items():
            f.attrs[k] = _attr(v)
        f.attrs["stop_reason"] = stop_reason
        f.attrs["complete"] = complete
        t = f[TIME][...]
        f.attrs["duration_s"] = float(t[-1]) if len(t) and t[-1] > 0 else 0.0


def _discard_writes(f: h5py.File) -> None:
    """Point the descriptor of ``f`` (sec2 driver) at /dev/null: what HDF5 still writes is dropped."""
    try:
        fd = f.id.get_vfd_handle()
        null = os.open(os.devnull, os.O_RDWR)
    except Exception:  # noqa: BLE001 - not a plain file descriptor: nothing to do
        return
    try:
        if isinstance(fd, int) and fd >= 0:
            os.dup2(null, fd)
    except OSError:
        pass
    finally:
        os.close(null)


def _rename_no_replace(src: Path, dst: Path) -> None:
    """Put a finished file under its final name -- never over an existing file."""
    os.link(src, dst)           # FileExistsError if dst exists: nothing is replaced
    os.unlink(src)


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

    Raises :class:`EpisodeError` (path + reason) for anything malformed.
    """
    path = Path(path)
    f = open_episode(path)
    try:
        wanted = None if attrs is None else ("agent", "complete", "schema_version", *attrs)
        attrs = read_attrs(f, wanted)
        missing = [a for a in ("agent", "complete", "schema_version") if a not in attrs]
        if missing:
            raise EpisodeError(f"{path}: missing attribute(s) {', '.join(missing)}")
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
            ep.images = f[IMAGES][...]
        for name in extra:
            if name in f:
                ep.extra[name] = f[name][...]
        return ep
    finally:
        f.close()


# ---------------------------------------------------------------------------
# Dataset manifest
# ---------------------------------------------------------------------------


def read_manifest(folder: str | Path) -> dict[str, Any]:
    p = Path(folder) / MANIFEST
    if not p.exists():
        return {"schema_version": SCHEMA_VERSION, "created": utc_timestamp(), "runs": [], "trials": []}
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise EpisodeError(f"{p}: unreadable manifest ({e})") from None
    data.setdefault("runs", [])
    data.setdefault("trials", [])
    return data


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
