"""Export trials as a LeRobot v3.0 dataset (``squeezelab export --format lerobot``).

(Over 400 lines on purpose: the whole v3.0 layout -- info, stats, tasks, episodes, data, videos --
written in one pass, in the order LeRobot reads it.)

Written with pyarrow (parquet) and PyAV (mp4), the extra ``[export]``; lerobot itself
is not needed (and cannot be installed beside squeezelab's torch).  The layout is
LeRobot's ``codebase_version`` "v3.0" (lerobot 0.4.x)::

    meta/info.json                         fps, features, path templates, totals, file size limits
    meta/stats.json                        per feature: min, max, mean, std, count, q01 q10 q50 q90 q99
    meta/tasks.parquet                     task strings (the index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: length, tasks, where its frames
                                           and video lie, stats/<feature>/<stat>, and squeezelab's
                                           per-trial metadata (sigma_pa, bottle, agent, source_file, ...)
    data/chunk-000/file-000.parquet        one row per frame, many episodes per file
    videos/observation.images.wrist/chunk-000/file-000.mp4   the episodes' frames back to back
    meta/squeezelab.json                   what was exported from where, and what was left out

Frames: one per control step (``fps`` = the control rate, 15 Hz).  ``timestamp`` is
``frame_index / fps`` (LeRobot decodes video frames at ``from_timestamp + timestamp``
within 1e-4 s); the measured time is the extra feature ``squeezelab.time`` (``/time``).

Features a LeRobot policy uses: ``observation.state`` (the 13-d opening + tactile
state), ``action`` and ``observation.images.wrist`` (video).  ``action`` is
(applied relative move, commanded opening) in mm by default: LeRobot loads a shape-(1,)
feature as a scalar per frame, and its ACT then fails on a 1-d action (``mat1 and mat2
shapes cannot be multiplied``), so the paper's 1-d move gets the commanded opening after
it beside it; ``action="move"`` exports the move alone (shape (1,)) for other readers.  Extra features are named so that LeRobot never takes them for policy
inputs (it treats every ``observation.*`` key as state): ``privileged.pressure``
(Pa absolute), ``privileged.scale_weight`` (g, the latest reading at the step),
``privileged.trigger`` (teleop; NaN for trials without a trigger), and
``squeezelab.time``, ``squeezelab.phase``, ``squeezelab.age``,
``squeezelab.agent_action``, ``squeezelab.command_width``.

Video: AV1 (libsvtav1, LeRobot's default: GOP 2, CRF 30, preset 12, yuv420p) when
PyAV's FFmpeg has the encoder, else H.264 (libx264, same GOP and CRF).

The whole dataset is written into a temporary folder beside OUT and renamed into
place at the end: a killed export leaves no dataset under OUT (LeRobot's own
writer leaves an unreadable one when it dies before ``finalize``).
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from squeezelab import __version__
from squeezelab.episodes import (
    ACTION, AGE, AGE_NAMES, AGENT_ACTION, COMMAND_WIDTH, IMAGE_CAM, QPOS, QPOS_NAMES, STATE_DIM, TRIGGER,
    read_episode,
)
from squeezelab.export import (
    ExportError, TrialRef, check_finite, finite_or_none, one_value, output_folder, trials_to_export, write_json,
)
from squeezelab.metrics import scale_fit, sigma

CODEBASE_VERSION = "v3.0"
DEFAULT_REPO_ID = "squeezelab/squeeze"
TASK = "Squeeze the inverted bottle so that the liquid flows onto the scale at a constant rate."
ROBOT_TYPE = "ur3_schunk_egk40"

STATE_KEY = "observation.state"
ACTION_KEY = "action"
VIDEO_KEY = f"observation.images.{IMAGE_CAM}"
PRESSURE_KEY = "privileged.pressure"
SCALE_KEY = "privileged.scale_weight"
TRIGGER_KEY = "privileged.trigger"
TIME_KEY = "squeezelab.time"
PHASE_KEY = "squeezelab.phase"
AGE_KEY = "squeezelab.age"
AGENT_ACTION_KEY = "squeezelab.agent_action"
COMMAND_WIDTH_KEY = "squeezelab.command_width"

CHUNKS_SIZE = 1000              # files per chunk folder
DATA_FILE_MB = 100              # LeRobot's size limits per file
VIDEO_FILE_MB = 200
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STAT_NAMES = ("min", "max", "mean", "std", "count") + tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
IMAGE_STAT_FRAMES = 100         # frames per episode sampled for the image stats

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"

DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def _deps():
    try:
        import av
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ModuleNotFoundError as e:
        raise ExportError(f"the LeRobot export needs {e.name}: pip install 'squeezelab[export]'") from None
    return pa, pq, av


def pick_codec(requested: str = "auto") -> str:
    """``auto``: AV1 (libsvtav1) when PyAV's FFmpeg can encode it, else H.264 (libx264)."""
    _, _, av = _deps()
    names = {"av1": "libsvtav1", "libsvtav1": "libsvtav1", "h264": "libx264", "libx264": "libx264"}
    order = ["libsvtav1", "libx264"] if requested == "auto" else [names.get(requested, requested)]
    for name in order:
        try:
            av.codec.Codec(name, "w")
            return name
        except Exception:  # noqa: BLE001 - PyAV raises different errors for an unknown codec
            continue
    raise ExportError(f"PyAV's FFmpeg has no encoder {order[0]!r} (try --vcodec h264)")


# ---------------------------------------------------------------------------
# Statistics (LeRobot's per-feature dict: min max mean std count and quantiles)
# ---------------------------------------------------------------------------


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Stats over the first axis of a (N, d) array; NaN entries are left out."""
    x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    out: dict[str, np.ndarray] = {"count": np.array([len(x)], dtype=np.int64)}
    if len(x) == 0 or not np.isfinite(x).any():
        nan = np.full(x.shape[1], np.nan)
        out.update({k: nan.copy() for k in STAT_NAMES if k != "count"})
        return out
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)      # an all-NaN column stays NaN
        out["min"] = np.nanmin(x, axis=0)
        out["max"] = np.nanmax(x, axis=0)
        out["mean"] = np.nanmean(x, axis=0)
        out["std"] = np.nanstd(x, axis=0)
        for q in QUANTILES:
            out[f"q{int(q * 100):02d}"] = np.nanquantile(x, q, axis=0)
    return out


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of (N, H, W, 3) uint8 frames, in [0, 1], shaped (3, 1, 1) like LeRobot's."""
    n = len(frames)
    pick = np.unique(np.linspace(0, n - 1, min(n, IMAGE_STAT_FRAMES)).round().astype(int)) if n else []
    px = frames[pick].reshape(-1, 3).astype(np.float32) / 255.0
    s = feature_stats(px)
    out = {k: v.reshape(3, 1, 1) for k, v in s.items() if k != "count"}
    out["count"] = np.array([len(pick)], dtype=np.int64)
    return out


def aggregate_stats(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Dataset stats from per-episode stats (LeRobot's rule: count-weighted mean and pooled
    variance; quantiles as the count-weighted mean of the episodes')."""
    counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
    total = counts.sum()
    shape = parts[0]["mean"].shape
    w = counts.reshape((-1,) + (1,) * len(shape))
    means = np.stack([p["mean"] for p in parts])
    var = np.stack([p["std"] ** 2 for p in parts])
    mean = (means * w).sum(0) / total
    out = {
        "min": np.min(np.stack([p["min"] for p in parts]), axis=0),
        "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
        "mean": mean,
        "std": np.sqrt(((var + (means - mean) ** 2) * w).sum(0) / total),
        "count": np.array([int(total)], dtype=np.int64),
    }
    for k in STAT_NAMES:
        if k.startswith("q"):
            out[k] = (np.stack([p[k] for p in parts]) * w).sum(0) / total
    return out


def _jsonable(stats: dict[str, np.ndarray]) -> dict[str, Any]:
    def clean(v):
        if isinstance(v, list):
            return [clean(x) for x in v]
        return None if isinstance(v, float) and not math.isfinite(v) else v
    return {k: clean(np.asarray(v).tolist()) for k, v in stats.items()}


# ---------------------------------------------------------------------------
# Writers: parquet files and mp4 files that roll over at LeRobot's size limits
# ---------------------------------------------------------------------------


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


class _RollingParquet:
    """Appends tables (one per episode) to data/chunk-CCC/file-FFF.parquet, starting the
    next file when the current one would pass ``limit_mb`` (its in-memory size, which is
    at least its size on disk)."""

    def __init__(self, root: Path, template: str, schema, limit_mb: float) -> None:
        self.pa, self.pq, _ = _deps()
        self.root, self.template, self.schema = root, template, schema
        self.limit = limit_mb * 1024 * 1024
        self.chunk, self.file = 0, 0
        self.writer = None
        self.bytes = 0

    def write(self, table) -> tuple[int, int]:
        if self.writer is not None and self.bytes + table.nbytes > self.limit:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file)
        if self.writer is None:
            path = self.root / self.template.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = self.pq.ParquetWriter(path, self.schema, compression="snappy")
            self.bytes = 0
        self.writer.write_table(table)
        self.bytes += table.nbytes
        return self.chunk, self.file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class _RollingVideo:
    """Encodes episodes back to back into videos/<key>/chunk-CCC/file-FFF.mp4 with PyAV.
    Frame k of a file has pts k in a 1/fps time base, so an episode that starts at frame
    s of its file starts at ``s / fps`` s (its ``from_timestamp``)."""

    def __init__(self, root: Path, key: str, fps: int, shape: tuple[int, int], codec: str,
                 gop: int = 2, crf: int = 30, limit_mb: float = VIDEO_FILE_MB) -> None:
        _, _, self.av = _deps()
        self.root, self.key, self.fps, self.codec = root, key, fps, codec
        self.h, self.w = shape
        if self.h % 2 or self.w % 2:
            raise ExportError(f"camera {self.h}x{self.w}: yuv420p video needs an even height and width")
        self.options = {"g": str(gop), "crf": str(crf)}
        if codec == "libsvtav1":
            self.options["preset"] = "12"
        self.limit = limit_mb * 1024 * 1024
        self.chunk, self.file = 0, 0
        self.container = None
        self.stream = None
        self.frames = 0
        self.bytes = 0
        self.paths: list[Path] = []

    def _open(self) -> None:
        os.environ.setdefault("SVT_LOG", "1")          # libsvtav1 prints its whole config otherwise
        path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = self.av.open(str(path), "w")
        self.stream = self.container.add_stream(self.codec, rate=self.fps, options=self.options)
        self.stream.width, self.stream.height, self.stream.pix_fmt = self.w, self.h, "yuv420p"
        self.frames, self.bytes = 0, 0
        self.paths.append(path)

    def _mux(self, packets) -> None:
        for p in packets:
            self.bytes += p.size
            self.container.mux(p)

    def add_episode(self, frames: np.ndarray) -> dict[str, Any]:
        if self.container is not None and self.bytes > self.limit:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file)
        if self.container is None:
            self._open()
        start = self.frames
        tb = Fraction(1, self.fps)
        for img in frames:
            vf = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            vf.pts, vf.time_base = self.frames, tb
            self._mux(self.stream.encode(vf))
            self.frames += 1
        return {
            f"videos/{self.key}/chunk_index": self.chunk,
            f"videos/{self.key}/file_index": self.file,
            f"videos/{self.key}/from_timestamp": start / self.fps,
            f"videos/{self.key}/to_timestamp": self.frames / self.fps,
        }

    def close(self) -> None:
        if self.container is not None:
            self._mux(self.stream.encode())
            self.container.close()
            self.container = None


def video_info(path: Path) -> dict[str, Any]:
    """The ``info`` entry of a video feature, read back from the file as LeRobot does."""
    _, _, av = _deps()
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return {
            "video.height": s.height, "video.width": s.width, "video.codec": s.codec.canonical_name,
            "video.pix_fmt": s.pix_fmt, "video.is_depth_map": False, "video.fps": int(s.base_rate),
            "video.channels": 3, "has_audio": len(c.streams.audio) > 0,
        }


# ---------------------------------------------------------------------------
# The export
# ---------------------------------------------------------------------------


@dataclass
class LeRobotExport:
    out: Path
    episodes: int
    frames: int
    codec: str | None
    fps: int
    exported: list[Path] = field(default_factory=list)
    left_out: list[tuple[Path, str]] = field(default_factory=list)
    seconds: float = 0.0


ACTION_MODES = {"move+width": ["move_mm", "command_width_mm"], "move": ["move_mm"]}


def features_for(image_shape: tuple[int, int] | None, with_trigger: bool,
                 action: str = "move+width") -> dict[str, dict[str, Any]]:
    names = ACTION_MODES[action]
    feats: dict[str, dict[str, Any]] = {
        STATE_KEY: {"dtype": "float32", "shape": [STATE_DIM], "names": list(QPOS_NAMES)},
        ACTION_KEY: {"dtype": "float32", "shape": [len(names)], "names": names},
    }
    if image_shape is not None:
        feats[VIDEO_KEY] = {"dtype": "video", "shape": [image_shape[0], image_shape[1], 3],
                            "names": ["height", "width", "channels"]}
    feats[PRESSURE_KEY] = {"dtype": "float64", "shape": [1], "names": ["pressure_pa"]}
    feats[SCALE_KEY] = {"dtype": "float32", "shape": [1], "names": ["weight_g"]}
    if with_trigger:
        feats[TRIGGER_KEY] = {"dtype": "float32", "shape": [1], "names": ["trigger"]}
    feats[TIME_KEY] = {"dtype": "float64", "shape": [1], "names": ["time_s"]}
    feats[PHASE_KEY] = {"dtype": "int64", "shape": [1], "names": ["phase"]}
    feats[AGE_KEY] = {"dtype": "float32", "shape": [len(AGE_NAMES)], "names": [f"{n}_s" for n in AGE_NAMES]}
    feats[AGENT_ACTION_KEY] = {"dtype": "float32", "shape": [1], "names": ["move_mm"]}
    feats[COMMAND_WIDTH_KEY] = {"dtype": "float32", "shape": [1], "names": ["width_mm"]}
    feats.update(DEFAULT_FEATURES)
    return feats


def _arrow_type(pa, ft: dict[str, Any]):
    base = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}[ft["dtype"]]
    shape = ft["shape"]
    return base if shape == [1] else pa.list_(base, shape[0])


def _hf_feature(ft: dict[str, Any]) -> dict[str, Any]:
    """The `datasets` library's description of a column (what LeRobot writes in the parquet footer)."""
    value = {"dtype": ft["dtype"], "_type": "Value"}
    return value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0], "_type": "List"}


def data_schema(features: dict[str, dict[str, Any]]):
    pa, _, _ = _deps()
    cols = {k: ft for k, ft in features.items() if ft["dtype"] not in ("video", "image")}
    schema = pa.schema([pa.field(k, _arrow_type(pa, ft)) for k, ft in cols.items()])
    hf = {"info": {"features": {k: _hf_feature(ft) for k, ft in cols.items()}}}
    return schema.with_metadata({"huggingface": json.dumps(hf)})


def _hold(t_query: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The latest reading at or before each query time (the first one before it); NaN without readings."""
    if len(t) == 0:
        return np.full(len(t_query), np.nan)
    i = np.searchsorted(t, t_query, side="right") - 1
    return np.asarray(v, dtype=np.float64)[np.clip(i, 0, None)]


def _columns(ep, features: dict[str, dict[str, Any]], fps: int, frame0: int, episode: int) -> dict[str, np.ndarray]:
    n = len(ep.time)
    ex = ep.extra
    width = np.asarray(ex.get(COMMAND_WIDTH, np.full(n, np.nan)), dtype=np.float32)
    move = ep.action[:, 0].astype(np.float32)
    cols: dict[str, np.ndarray] = {
        STATE_KEY: ep.qpos.astype(np.float32),
        ACTION_KEY: move if features[ACTION_KEY]["shape"] == [1] else np.stack([move, width], axis=1),
        PRESSURE_KEY: ep.pressure.astype(np.float64),
        SCALE_KEY: _hold(ep.time, ep.scale_time, ep.scale_weight).astype(np.float32),
        TIME_KEY: ep.time.astype(np.float64),
        PHASE_KEY: (ep.phase if ep.phase is not None else np.ones(n)).astype(np.int64),
        AGE_KEY: np.asarray(ex.get(AGE, np.full((n, len(AGE_NAMES)), np.nan)), dtype=np.float32),
        AGENT_ACTION_KEY: np.asarray(ex.get(AGENT_ACTION, np.full((n, 1), np.nan)), dtype=np.float32)[:, 0],
        COMMAND_WIDTH_KEY: width,
        "timestamp": (np.arange(n, dtype=np.float64) / fps).astype(np.float32),
        "frame_index": np.arange(n, dtype=np.int64),
        "episode_index": np.full(n, episode, dtype=np.int64),
        "index": np.arange(frame0, frame0 + n, dtype=np.int64),
        "task_index": np.zeros(n, dtype=np.int64),
    }
    if TRIGGER_KEY in features:
        cols[TRIGGER_KEY] = np.asarray(ex.get(TRIGGER, np.full(n, np.nan)), dtype=np.float32)
    return cols


def _table(pa, schema, cols: dict[str, np.ndarray]):
    arrays = []
    for f in schema:
        v = cols[f.name]
        if pa.types.is_fixed_size_list(f.type):
            flat = pa.array(np.ascontiguousarray(v).reshape(-1), type=f.type.value_type)
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, f.type.list_size))
        else:
            arrays.append(pa.array(v, type=f.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def _tasks_table(pa, tasks: list[str]):
    """meta/tasks.parquet as pandas writes it (LeRobot reads it with ``pd.read_parquet``
    and looks tasks up by the index): a ``task_index`` column and the task strings as the index."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "attributes": {}, "creator": {"library": "squeezelab", "version": __version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema([pa.field("task_index", pa.int64()), pa.field("__index_level_0__", pa.string())],
                       metadata={"pandas": json.dumps(pandas_meta)})
    return pa.Table.from_arrays([pa.array(range(len(tasks)), pa.int64()), pa.array(tasks, pa.string())],
                                schema=schema)


def _episode_meta(r: TrialRef, ep) -> dict[str, Any]:
    a = r.attrs
    fit = scale_fit(ep.scale_time, ep.scale_weight)
    cfg_rig = r.rig

    def opt_int(k):
        v = a.get(k)
        try:
            return None if v is None or v == "null" else int(v)
        except (TypeError, ValueError):
            return None

    def opt_str(k):
        v = a.get(k)
        return None if v in (None, "null", "") else str(v)

    return {
        "source_file": str(r.path.resolve()),
        "source_dataset": str(r.folder.resolve()),
        "rig": cfg_rig,
        "trial": opt_int("trial"),
        "bottle": opt_int("bottle"),
        "trial_in_bottle": opt_int("trial_in_bottle"),
        "agent": str(a.get("agent", "?")),
        "trained_on": opt_str("trained_on"),
        "operator": opt_str("operator"),
        "complete": bool(a.get("complete", False)),
        "stop_reason": str(a.get("stop_reason", "?")),
        "sigma_pa": finite_or_none(sigma(ep.time, ep.pressure)),
        "flow_g_s": finite_or_none(fit.slope),
        "rmse_g": finite_or_none(fit.rmse),
        "duration_s": finite_or_none(a.get("duration_s")),
        "p_rest_pa": finite_or_none(a.get("p_rest")),
        "p_init_pa": finite_or_none(a.get("p_init")),
        "setpoint_pa": finite_or_none(a.get("setpoint")),
        "sim": bool(a.get("sim", False)),
        "seed": opt_int("seed"),
        "schema_version": opt_int("schema_version"),
    }


_META_TYPES = {
    "source_file": "string", "source_dataset": "string", "rig": "string", "trial": "int64", "bottle": "int64",
    "trial_in_bottle": "int64", "agent": "string", "trained_on": "string", "operator": "string",
    "complete": "bool", "stop_reason": "string", "sigma_pa": "float64", "flow_g_s": "float64",
    "rmse_g": "float64", "duration_s": "float64", "p_rest_pa": "float64", "p_init_pa": "float64",
    "setpoint_pa": "float64", "sim": "bool", "seed": "int64", "schema_version": "int64",
}


def _episodes_table(pa, rows: list[dict[str, Any]], features: dict[str, dict[str, Any]]):
    types = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_()}
    cols: dict[str, Any] = {}
    names = list(rows[0])
    for name in names:
        vals = [row[name] for row in rows]
        if name == "tasks":
            cols[name] = pa.array(vals, pa.list_(pa.string()))
        elif name in _META_TYPES:
            cols[name] = pa.array(vals, types[_META_TYPES[name]])
        elif name.startswith("stats/"):
            # nested lists of float64 (count: int64), as pyarrow makes of LeRobot's numpy stats
            cols[name] = pa.array([np.asarray(v).tolist() for v in vals])
        elif name.endswith("_timestamp"):
            cols[name] = pa.array(vals, pa.float64())
        else:
            cols[name] = pa.array(vals, pa.int64())
    return pa.table(cols)


def export_lerobot(
    inputs: Iterable[str | Path],
    out: str | Path,
    *,
    include_incomplete: bool = False,
    repo_id: str = DEFAULT_REPO_ID,
    vcodec: str = "auto",
    action: str = "move+width",
    overwrite: bool = False,
    task: str = TASK,
    progress: Callable[[int, int, Path], None] | None = None,
) -> LeRobotExport:
    """Write the chosen trials of ``inputs`` (folders or trial files) as a LeRobot v3.0 dataset at ``out``."""
    pa, pq, _ = _deps()
    t_start = time.perf_counter()
    out = Path(out)
    inputs = [inputs] if isinstance(inputs, (str, Path)) else list(inputs)
    if action not in ACTION_MODES:
        raise ExportError(f"--action must be one of {', '.join(ACTION_MODES)}, not {action!r}")
    with output_folder(out, overwrite=overwrite, inputs=inputs) as root:
        refs, left_out = trials_to_export(inputs, include_incomplete)
        rate = one_value(refs, "control rate", lambda r: r.rate_hz)
        if abs(rate - round(rate)) > 1e-9 or round(rate) <= 0:
            raise ExportError(f"LeRobot needs a whole number of frames per second; the trials run at {rate:g} Hz")
        fps = int(round(rate))
        image_shape = one_value(refs, "camera size", lambda r: r.image_shape)
        with_trigger = any(r.has_trigger for r in refs)
        features = features_for(image_shape, with_trigger, action)
        codec = pick_codec(vcodec) if image_shape is not None else None
        schema = data_schema(features)
        numeric = [k for k, ft in features.items() if ft["dtype"] not in ("video", "image")]

        data = _RollingParquet(root, DATA_PATH, schema, DATA_FILE_MB)
        video = (_RollingVideo(root, VIDEO_KEY, fps, image_shape, codec, limit_mb=VIDEO_FILE_MB)
                 if image_shape is not None else None)
        rows: list[dict[str, Any]] = []
        all_cols: dict[str, list[np.ndarray]] = {k: [] for k in numeric}
        img_stats: list[dict[str, np.ndarray]] = []
        frame0 = 0
        try:
            for i, r in enumerate(refs):
                if progress is not None:
                    progress(i, len(refs), r.path)
                ep = read_episode(r.path, images=image_shape is not None,
                                  extra=(AGE, AGENT_ACTION, COMMAND_WIDTH, TRIGGER))
                check_finite(r.path, **{QPOS: ep.qpos, ACTION: ep.action, COMMAND_WIDTH: ep.extra.get(COMMAND_WIDTH)})
                n = len(ep.time)
                cols = _columns(ep, features, fps, frame0, i)
                chunk, file = data.write(_table(pa, schema, cols))
                row: dict[str, Any] = {"episode_index": i, "tasks": [task], "length": n,
                                       "data/chunk_index": chunk, "data/file_index": file,
                                       "dataset_from_index": frame0, "dataset_to_index": frame0 + n}
                ep_stats = {k: feature_stats(cols[k]) for k in numeric}
                if video is not None:
                    if ep.images is None or len(ep.images) != n:
                        raise ExportError(f"{r.path}: {0 if ep.images is None else len(ep.images)} frames "
                                          f"for {n} steps")
                    row.update(video.add_episode(ep.images))
                    ep_stats[VIDEO_KEY] = image_stats(ep.images)
                    img_stats.append(ep_stats[VIDEO_KEY])
                row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
                for k, s in ep_stats.items():
                    for stat in STAT_NAMES:
                        row[f"stats/{k}/{stat}"] = s[stat]
                row.update(_episode_meta(r, ep))
                rows.append(row)
                for k in numeric:
                    all_cols[k].append(cols[k])
                frame0 += n
        finally:
            data.close()
            if video is not None:
                video.close()

        ep_path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_episodes_table(pa, rows, features), ep_path, compression="snappy")
        pq.write_table(_tasks_table(pa, [task]), root / "meta" / "tasks.parquet")
        stats = {k: feature_stats(np.concatenate(all_cols[k])) for k in numeric}
        if video is not None:
            stats[VIDEO_KEY] = aggregate_stats(img_stats)
            features[VIDEO_KEY]["info"] = video_info(video.paths[0])
        write_json(root / "meta" / "stats.json", {k: _jsonable(v) for k, v in stats.items()}, indent=4)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": ROBOT_TYPE,
            "total_episodes": len(rows),
            "total_frames": frame0,
            "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "fps": fps,
            "splits": {"train": f"0:{len(rows)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if video is not None else None,
            "features": features,
        }
        write_json(root / "meta" / "squeezelab.json", {
            "software_version": __version__, "repo_id": repo_id, "video_codec": codec,
            "inputs": [str(Path(p)) for p in inputs],
            "episodes": [str(r.path.resolve()) for r in refs],
            "left_out": [{"file": str(p), "reason": why} for p, why in left_out],
        }, indent=1)
        write_json(root / "meta" / "info.json", info, indent=4)
    return LeRobotExport(out=out, episodes=len(rows), frames=frame0, codec=codec, fps=fps,
                         exported=[r.path for r in refs], left_out=left_out,
                         seconds=time.perf_counter() - t_start)
