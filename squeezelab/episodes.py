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
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import h5py
import numpy as np

from squeezelab import SCHEMA_VERSION, __version__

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

QPOS_NAMES: tuple[str, ...] = ("width_mm",) + tuple(
    f"taxel{i}_{axis}_n" for i in range(4) for axis in ("fx", "fy", "fz")
)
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


_COLUMNS = {
    # name: (dtype, per-record shape or None when taken from the record, attribute on StepRecord)
    TIME: (np.float64, (), "t"),
    PHASE: (np.int8, (), "phase"),
    PRESSURE: (np.float64, (), "pressure"),
    AGE: (np.float32, (4,), "ages"),
    TIMING_TICK: (np.int64, (), "tick"),
    TIMING_SCHEDULED: (np.float64, (), "scheduled"),
    TIMING_ACTUAL: (np.float64, (), "actual"),
    TIMING_COMPUTE: (np.float32, (), "compute"),
}
_OPTIONAL_COLUMNS = {
    QPOS: (np.float32, (STATE_DIM,), "qpos"),
    ACTION: (np.float32, (1,), "action"),
    AGENT_ACTION: (np.float32, (1,), "agent_action"),
    COMMAND_WIDTH: (np.float32, (), "command_width"),
    TRIGGER: (np.float32, (), "trigger"),
}


class EpisodeWriter:
    """Writes one trial file from a background thread; the control loop never waits on disk.

    ``append``/``add_scale``/``add_pressure`` only put items on a queue.
    ``finish`` asks the thread to write what is left, set the final
    attributes, close the file and rename it into place; ``wait`` blocks until
    that is done (call it through ``asyncio.to_thread``).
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
    ) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name("." + self.path.name + ".partial")
        self.attrs = dict(attrs)
        self.image_shape = image_shape
        self.compression = None if compression == "none" else compression
        self.flush_every = flush_every
        self.with_gripper = with_gripper
        self.with_trigger = with_trigger
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._done = threading.Event()
        self.error: BaseException | None = None
        self.steps = 0
        self._thread = threading.Thread(target=self._run, name=f"writer-{self.path.name}", daemon=True)
        self._thread.start()

    # -- producer side (event loop) -------------------------------------------
    def append(self, rec: StepRecord) -> None:
        self._q.put(("step", rec))

    def add_scale(self, times: Sequence[float], grams: Sequence[float], stable: Sequence[bool]) -> None:
        if len(times):
            self._q.put(("scale", (list(times), list(grams), list(stable))))

    def add_pressure(self, times: Sequence[float], pascal: Sequence[float]) -> None:
        if len(times):
            self._q.put(("bottle", (list(times), list(pascal))))

    def finish(self, stop_reason: str, complete: bool, t_origin: float = 0.0, **attrs: Any) -> None:
        """Close the trial.  Records carry raw clock times; ``t_origin`` (the clock
        time regulation started) is subtracted from every time dataset."""
        if stop_reason not in STOP_REASONS:
            raise ValueError(f"unknown stop reason {stop_reason!r}")
        self._q.put(("finish", (stop_reason, bool(complete), float(t_origin), attrs)))

    def wait(self, timeout: float | None = 60.0) -> Path:
        if not self._done.wait(timeout):
            raise EpisodeWriteError(f"writer for {self.path.name} did not finish in {timeout} s")
        if self.error is not None:
            raise EpisodeWriteError(f"writing {self.path.name} failed: {self.error}") from self.error
        return self.path

    @property
    def done(self) -> bool:
        return self._done.is_set()

    # -- writer thread --------------------------------------------------------
    def _run(self) -> None:
        f = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            f = h5py.File(self.tmp, "w", libver="latest")
            self._init_file(f)
            steps: list[StepRecord] = []
            rows: dict[tuple[str, ...], list[list]] = {}
            while True:
                kind, item = self._q.get()
                if kind == "step":
                    steps.append(item)
                    if len(steps) >= self.flush_every:
                        self._flush(f, steps, rows)
                        steps, rows = [], {}
                elif kind == "scale" or kind == "bottle":
                    names = (SCALE_TIME, SCALE_WEIGHT, SCALE_STABLE) if kind == "scale" else (BOTTLE_TIME, BOTTLE_PRESSURE)
                    buf = rows.setdefault(names, [[] for _ in names])
                    for col, vals in zip(buf, item):
                        col.extend(vals)
                elif kind == "finish":
                    self._flush(f, steps, rows)
                    stop_reason, complete, t_origin, attrs = item
                    self._finalise(f, stop_reason, complete, t_origin, attrs)
                    f.close()
                    f = None
                    os.replace(self.tmp, self.path)
                    return
        except BaseException as e:  # noqa: BLE001 - reported through wait()
            self.error = e
            if f is not None:
                try:
                    f.attrs["complete"] = False
                    f.attrs["stop_reason"] = "fault"
                    f.close()
                except Exception:  # noqa: BLE001
                    pass
        finally:
            self._done.set()

    def _flush(self, f: h5py.File, steps: list[StepRecord], rows: dict[tuple[str, ...], list[list]]) -> None:
        self._write_steps(steps)
        for names, cols in rows.items():
            self._append_rows(names, cols)
        f.flush()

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
        cols = dict(_COLUMNS)
        if self.with_gripper:
            for k in (QPOS, ACTION, AGENT_ACTION, COMMAND_WIDTH):
                cols[k] = _OPTIONAL_COLUMNS[k]
        if self.with_trigger:
            cols[TRIGGER] = _OPTIONAL_COLUMNS[TRIGGER]
        self._cols = cols
        self._ds: dict[str, h5py.Dataset] = {}
        for name, (dtype, shape, _) in cols.items():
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

    def _write_steps(self, buf: list[StepRecord]) -> None:
        if not buf:
            return
        n0 = self.steps
        n1 = n0 + len(buf)
        for name, (dtype, shape, attr) in self._cols.items():
            vals = [getattr(r, attr) for r in buf]
            arr = np.asarray([np.full(shape, np.nan) if v is None else v for v in vals], dtype=dtype)
            arr = arr.reshape((len(buf),) + shape)
            ds = self._ds[name]
            ds.resize((n1,) + shape)
            ds[n0:n1] = arr
        if self.image_shape is not None:
            h, w = self.image_shape
            blank = np.zeros((h, w, 3), np.uint8)
            frames = np.stack([r.image if r.image is not None and r.image.shape == (h, w, 3) else blank
                               for r in buf])
            ds = self._ds[IMAGES]
            ds.resize((n1, h, w, 3))
            ds[n0:n1] = frames
        self.steps = n1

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
            for name in (TIME, TIMING_SCHEDULED, TIMING_ACTUAL, SCALE_TIME, BOTTLE_TIME):
                if name in f and f[name].shape[0]:
                    f[name][...] = f[name][...] - t_origin
        f.attrs["t_origin"] = t_origin
        for k, v in attrs.items():
            f.attrs[k] = _attr(v)
        f.attrs["stop_reason"] = stop_reason
        f.attrs["complete"] = complete
        t = f[TIME][...]
        f.attrs["duration_s"] = float(t[-1]) if len(t) and t[-1] > 0 else 0.0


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


def read_attrs(f: h5py.File) -> dict[str, Any]:
    return {k: _decode_attr(v) for k, v in f.attrs.items()}


def open_episode(path: str | Path) -> h5py.File:
    """Open a trial file read-only, with a clear error for anything that is not one."""
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise EpisodeError(f"{path}: no such file") from None
    except OSError as e:
        msg = str(e)
        reason = "truncated or corrupt HDF5 file" if "truncated" in msg or "signature" in msg.lower() \
            else "not an HDF5 file" if "file signature not found" in msg else f"unreadable ({msg.splitlines()[0]})"
        raise EpisodeError(f"{path}: {reason}") from None
    return f


def _need(f: h5py.File, name: str, path: Path) -> h5py.Dataset:
    if name not in f:
        raise EpisodeError(f"{path}: missing /{name}")
    obj = f[name]
    if not isinstance(obj, h5py.Dataset):
        raise EpisodeError(f"{path}: /{name} is not a dataset")
    return obj


def read_episode(
    path: str | Path,
    *,
    images: bool = False,
    gripper: bool = True,
    extra: Iterable[str] = (),
) -> Episode:
    """Read one trial.  Only pressure, time and scale are required; ``images``
    and ``gripper`` data are read when asked for and present.

    Raises :class:`EpisodeError` (path + reason) for anything malformed.
    """
    path = Path(path)
    f = open_episode(path)
    try:
        attrs = read_attrs(f)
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
        if PHASE in f:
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


def _now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def read_manifest(folder: str | Path) -> dict[str, Any]:
    p = Path(folder) / MANIFEST
    if not p.exists():
        return {"schema_version": SCHEMA_VERSION, "created": _now_iso(), "runs": [], "trials": []}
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
    data["updated"] = _now_iso()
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
        "finished": _now_iso(),
    }


def dataset_id(folder: str | Path) -> str:
    """A short stable id of a dataset folder's finished trials (names and sizes)."""
    h = hashlib.sha256()
    for p in list_episodes(folder):
        h.update(p.name.encode())
        h.update(str(p.stat().st_size).encode())
    return h.hexdigest()[:12]
