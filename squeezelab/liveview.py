"""A live view of the trials in rerun (extra ``[view]``, rerun-sdk).

``squeezelab collect --view rerun`` (and ``eval``) stream every control step to a
rerun viewer: the pressure with its setpoint (Pa above ``P_rest``), the gripper
opening, commanded opening and move, the Gello trigger, the scale weight, the
fingertip forces and the wrist image.  ``--view rrd:FILE`` saves the stream to an
``.rrd`` file instead (no viewer needed: for headless rigs; open it later with
``rerun FILE``); ``--view connect:URL`` sends it to a viewer elsewhere (``rerun
--serve-web`` or a desktop viewer's gRPC address).  ``squeezelab view TRIAL.hdf5``
replays a recorded trial the same way.

The control loop only hands each step to :class:`RerunObserver` (``step`` puts the
record on a bounded queue: a few microseconds); one background thread does all the
rerun calls, image logging included.  When the queue is full (the viewer or the
disk cannot keep up) steps are dropped from the view -- never waited for -- and
counted (``dropped``); the trial files are unaffected.

Entities (the same in the live view and the replay)::

    pressure/measured, pressure/setpoint, pressure/p_init   Pa above P_rest
    gripper/opening_mm, gripper/command_mm, gripper/move_mm
    trigger                                                  0..1 (teleop)
    scale/weight_g
    tactile/fx, tactile/fy, tactile/fz                        N, one series per taxel
    camera/wrist                                              the wrist image
    events                                                    trial started / finished

Timelines: live, ``clock`` (the rig clock, s: virtual on the simulated rig) and
``step`` (steps since the view opened); in a replay, ``time`` (the trial's ``/time``)
and ``step`` (its step index).
"""

from __future__ import annotations

import logging
import math
import os
import queue
import shutil
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from squeezelab.episodes import (
    AGE, COMMAND_WIDTH, TRIGGER, StepRecord, read_episode,
)

log = logging.getLogger(__name__)

APP_ID = "squeezelab"
TAXELS = 4


class ViewError(ValueError):
    """A bad ``--view`` value, or rerun-sdk missing (exit code 2)."""


def _rr():
    try:
        import rerun as rr
    except ModuleNotFoundError:
        raise ViewError("the live view needs rerun-sdk: pip install 'squeezelab[view]'") from None
    return rr


def parse_target(target: str) -> tuple[str, str | None]:
    """``rerun`` -> spawn a viewer; ``rrd:FILE`` -> save; ``connect:URL`` -> a viewer elsewhere."""
    if target in ("rerun", "spawn"):
        return "spawn", None
    for kind in ("rrd", "connect"):
        if target.startswith(kind + ":") and len(target) > len(kind) + 1:
            return kind, target[len(kind) + 1:]
    raise ViewError(f"--view {target!r}: use rerun (spawn a viewer), rrd:FILE (save) or connect:URL")


def _viewer_on_path() -> None:
    """rerun-sdk spawns the ``rerun`` executable from PATH; a venv's ``bin`` (where pip put it)
    is not on PATH when the venv is not activated (``.venv/bin/squeezelab ...``)."""
    if shutil.which("rerun") is None:
        here = Path(sys.executable).parent
        if (here / "rerun").exists():
            os.environ["PATH"] = f"{here}{os.pathsep}{os.environ.get('PATH', '')}"


def open_stream(target: str, *, recording_id: str | None = None):
    """A rerun RecordingStream sending to ``target`` (see :func:`parse_target`)."""
    rr = _rr()
    kind, arg = parse_target(target)
    stream = rr.RecordingStream(APP_ID, recording_id=recording_id or str(uuid.uuid4()))
    if kind == "rrd":
        path = Path(arg)
        path.parent.mkdir(parents=True, exist_ok=True)
        stream.save(str(path))
    elif kind == "connect":
        stream.connect_grpc(arg)
    else:
        _viewer_on_path()
        try:
            stream.spawn(memory_limit="25%")
        except RuntimeError as e:
            raise ViewError(f"--view rerun: cannot start the rerun viewer ({str(e).splitlines()[0]}); "
                            "use --view rrd:FILE and open it elsewhere") from None
    _log_styles(rr, stream)
    return stream


def finish_stream(stream: Any, target: str, timeout: float = 30.0) -> str | None:
    """Flush and disconnect; the first line of what went wrong (the viewer is gone, the
    disk is full), or None."""
    problem = None
    try:
        stream.flush(timeout_sec=timeout)
    except Exception as e:  # noqa: BLE001 - rerun raises RuntimeError for a sink that failed
        problem = str(e).splitlines()[0] if str(e) else type(e).__name__
    try:
        stream.disconnect()
    except Exception as e:  # noqa: BLE001
        problem = problem or str(e).splitlines()[0]
    return problem


def _log_styles(rr, s) -> None:
    """Static series names and colours, so the plots read without a legend hunt."""
    s.log("pressure/measured", rr.SeriesLines(names="pressure", colors=[31, 119, 180]), static=True)
    s.log("pressure/setpoint", rr.SeriesLines(names="setpoint", colors=[214, 39, 40]), static=True)
    s.log("pressure/p_init", rr.SeriesLines(names="P_init", colors=[150, 150, 150]), static=True)
    for axis in ("fx", "fy", "fz"):
        s.log(f"tactile/{axis}", rr.SeriesLines(names=[f"taxel{i} {axis}" for i in range(TAXELS)]), static=True)


def _f(x: Any) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return math.nan
    return x


class RerunObserver:
    """The control loop's observer: ``trial_started(attrs)``, ``step(record)``,
    ``scale(times, grams)``, ``trial_finished(result)``, then ``close()``.

    Every method only queues; a thread does the logging.  ``image_every`` logs one
    image per that many steps (1: every step); ``jpeg_quality`` compresses images
    (in the thread) before logging, for a remote viewer or a smaller .rrd.
    """

    def __init__(self, target: str, *, queue_size: int = 1024, image_every: int = 1,
                 jpeg_quality: int | None = None, stream: Any = None) -> None:
        self.rr = _rr()
        self.target = target
        self.stream = stream if stream is not None else open_stream(target)
        self.image_every = max(1, int(image_every))
        self.jpeg_quality = jpeg_quality
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self.dropped = 0
        self.logged = 0
        self.busy_s = 0.0           # time the thread spent in rerun calls
        self._steps = 0
        self._ref = math.nan        # P_rest of the trial in progress
        self._closed = False
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="rerun-view", daemon=True)
        self._thread.start()

    # -- called from the control loop (cheap) -----------------------------------
    def _put(self, item: tuple) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def trial_started(self, attrs: dict[str, Any]) -> None:
        self._put(("start", dict(attrs)))

    def step(self, rec: StepRecord) -> None:
        self._put(("step", rec))

    def scale(self, times: Sequence[float], grams: Sequence[float]) -> None:
        self._put(("scale", (list(times), list(grams))))

    def trial_finished(self, result: Any) -> None:
        self._put(("finish", result))

    def close(self, timeout: float = 30.0) -> None:
        """Log what is queued, flush and close the stream (the .rrd is complete after this)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._q.put(None, timeout=timeout)
        except queue.Full:
            pass
        self._thread.join(timeout)
        problem = finish_stream(self.stream, self.target, timeout)
        if problem:        # e.g. the viewer went away; the trial files are written anyway
            log.warning("live view: not all of it reached %s (%s)", self.target, problem)
            if self.error is None:
                self.error = RuntimeError(problem)
        if self.dropped:
            log.warning("live view: %d step(s) dropped (the view could not keep up)", self.dropped)

    def __enter__(self) -> "RerunObserver":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- the logging thread ---------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            t0 = time.perf_counter()
            try:
                kind, data = item
                if kind == "step":
                    self._log_step(data)
                elif kind == "scale":
                    self._log_scale(*data)
                elif kind == "start":
                    self._log_start(data)
                elif kind == "finish":
                    self._log_finish(data)
                self.logged += 1
            except Exception as e:  # noqa: BLE001 - a view problem must never stop a run
                if self.error is None:
                    log.warning("live view: %s: %s (further errors not shown)", type(e).__name__, e)
                self.error = e
            self.busy_s += time.perf_counter() - t0

    def _time(self, t: float) -> None:
        self.stream.set_time("clock", duration=float(t))
        self.stream.set_time("step", sequence=self._steps)

    def _log_start(self, attrs: dict[str, Any]) -> None:
        rr, s = self.rr, self.stream
        self._ref = _f(attrs.get("p_rest"))
        ref = self._ref if math.isfinite(self._ref) else 0.0
        self._setpoint = _f(attrs.get("setpoint")) - ref
        self._p_init = _f(attrs.get("p_init")) - ref
        s.set_time("step", sequence=self._steps)
        s.log("events", rr.TextLog(
            f"trial {attrs.get('trial')} started: agent {attrs.get('agent')}, bottle {attrs.get('bottle')}, "
            f"P_rest {_f(attrs.get('p_rest')):.0f} Pa, setpoint {self._setpoint:+.0f} Pa", level="INFO"))

    def _log_step(self, rec: StepRecord) -> None:
        rr, s = self.rr, self.stream
        self._time(rec.t)
        ref = self._ref if math.isfinite(self._ref) else 0.0
        s.log("pressure/measured", rr.Scalars(rec.pressure - ref))
        if math.isfinite(getattr(self, "_setpoint", math.nan)):
            s.log("pressure/setpoint", rr.Scalars(self._setpoint))
        if math.isfinite(getattr(self, "_p_init", math.nan)):
            s.log("pressure/p_init", rr.Scalars(self._p_init))
        if rec.qpos is not None:
            q = np.asarray(rec.qpos, dtype=np.float64)
            s.log("gripper/opening_mm", rr.Scalars(q[0]))
            forces = q[1:1 + 3 * TAXELS].reshape(TAXELS, 3)
            for j, axis in enumerate(("fx", "fy", "fz")):
                s.log(f"tactile/{axis}", rr.Scalars(forces[:, j]))
        if rec.command_width is not None:
            s.log("gripper/command_mm", rr.Scalars(float(rec.command_width)))
        if rec.action is not None:
            s.log("gripper/move_mm", rr.Scalars(float(rec.action)))
        if rec.trigger is not None:
            s.log("trigger", rr.Scalars(float(rec.trigger)))
        if rec.image is not None and self._steps % self.image_every == 0:
            img = rr.Image(rec.image)
            s.log("camera/wrist", img.compress(jpeg_quality=self.jpeg_quality) if self.jpeg_quality else img)
        self._steps += 1

    def _log_scale(self, times: list[float], grams: list[float]) -> None:
        rr, s = self.rr, self.stream
        for t, g in zip(times, grams):
            s.set_time("clock", duration=float(t))
            s.log("scale/weight_g", rr.Scalars(float(g)))

    def _log_finish(self, result: Any) -> None:
        rr, s = self.rr, self.stream
        get = (lambda k: result.get(k)) if isinstance(result, dict) else (lambda k: getattr(result, k, None))
        sig = _f(get("sigma_pa"))
        s.set_time("step", sequence=self._steps)
        s.log("events", rr.TextLog(
            f"trial {get('trial')} finished: {get('stop_reason')}, complete {get('complete')}, "
            f"{get('steps')} steps, σ {sig:.1f} Pa", level="INFO"))


class ChainedObserver:
    """Several observers as one (each gets every call)."""

    def __init__(self, *observers: Any) -> None:
        self.observers = [o for o in observers if o is not None]

    def __getattr__(self, name: str):
        calls = [getattr(o, name) for o in self.observers if hasattr(o, name)]

        def call(*a: Any, **k: Any) -> None:
            for c in calls:
                c(*a, **k)
        return call


def open_view(target: str | None, **options: Any) -> RerunObserver | None:
    """The observer for ``--view TARGET`` (None for no view)."""
    if not target:
        return None
    parse_target(target)
    return RerunObserver(target, **options)


# ---------------------------------------------------------------------------
# Replay of a recorded trial
# ---------------------------------------------------------------------------


def replay(path: str | Path, target: str, *, jpeg_quality: int | None = None) -> dict[str, Any]:
    """Log a recorded trial to ``target`` (``rerun`` / ``rrd:FILE`` / ``connect:URL``)."""
    rr = _rr()
    path = Path(path)
    ep = read_episode(path, images=True, extra=(TRIGGER, COMMAND_WIDTH, AGE))
    stream = open_stream(target, recording_id=f"{path.stem}-{uuid.uuid4().hex[:8]}")
    a = ep.attrs
    p_rest = _f(a.get("p_rest"))
    ref = p_rest if math.isfinite(p_rest) else 0.0
    n = len(ep.time)
    steps = np.arange(n)
    times = rr.TimeColumn("time", duration=ep.time)
    seqs = rr.TimeColumn("step", sequence=steps)

    def scalars(entity: str, values: np.ndarray) -> None:
        v = np.asarray(values, dtype=np.float64)
        stream.send_columns(entity, indexes=[times, seqs], columns=rr.Scalars.columns(scalars=v))

    stream.set_time("time", duration=float(ep.time[0]) if n else 0.0)
    stream.log("events", rr.TextLog(f"{path.name}: agent {ep.agent}, bottle {a.get('bottle')}, trial "
                                    f"{a.get('trial')}, stop {ep.stop_reason}, complete {ep.complete}"))
    scalars("pressure/measured", ep.pressure - ref)
    sp = _f(a.get("setpoint"))
    if math.isfinite(sp):
        scalars("pressure/setpoint", np.full(n, sp - ref))
    pi = _f(a.get("p_init"))
    if math.isfinite(pi):
        scalars("pressure/p_init", np.full(n, pi - ref))
    if ep.qpos is not None:
        scalars("gripper/opening_mm", ep.qpos[:, 0])
        forces = ep.qpos[:, 1:1 + 3 * TAXELS].reshape(n, TAXELS, 3)
        for j, axis in enumerate(("fx", "fy", "fz")):
            stream.send_columns(f"tactile/{axis}", indexes=[times, seqs],
                                columns=rr.Scalars.columns(scalars=forces[:, :, j].astype(np.float64)).partition(
                                    [TAXELS] * n))
        scalars("gripper/move_mm", ep.action[:, 0])
    if COMMAND_WIDTH in ep.extra:
        scalars("gripper/command_mm", ep.extra[COMMAND_WIDTH])
    if TRIGGER in ep.extra:
        scalars("trigger", ep.extra[TRIGGER])
    if len(ep.scale_time):
        stream.send_columns("scale/weight_g", indexes=[rr.TimeColumn("time", duration=ep.scale_time)],
                            columns=rr.Scalars.columns(scalars=ep.scale_weight))
    frames = 0
    if ep.images is not None:
        for k in range(n):
            stream.set_time("time", duration=float(ep.time[k]))
            stream.set_time("step", sequence=k)
            img = rr.Image(ep.images[k])
            stream.log("camera/wrist", img.compress(jpeg_quality=jpeg_quality) if jpeg_quality else img)
            frames += 1
    stream.set_time("time", duration=float(ep.time[-1]) if n else 0.0)
    stream.log("events", rr.TextLog(f"finished: {ep.stop_reason}"))
    problem = finish_stream(stream, target)
    if problem:
        raise ViewError(f"the replay did not reach {target}: {problem}")
    return {"steps": n, "frames": frames, "scale_readings": int(len(ep.scale_time))}
