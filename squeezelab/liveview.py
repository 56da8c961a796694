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

An ``.rrd`` (``--view rrd:PATH``, ``view --save PATH``) is one whole artefact, written
like every output (:func:`squeezelab.outputs.publish_file`): PATH is locked for the run,
rerun writes a temporary beside it (``.PATH.xxxx.partial.rrd``), and it is published
under PATH only after rerun flushed it, closed it (its file sink writes the RRD footer
and closes the file before ``disconnect`` returns) and the footer is there.  A PATH that exists is refused
at the start (``view --save PATH --overwrite`` replaces it; ``collect`` and ``eval``
have no ``--overwrite``); a full disk is one line naming PATH, a non-zero exit, and no
truncated ``.rrd`` under PATH.
"""

from __future__ import annotations

import atexit
import errno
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
from typing import Any, Iterable, Sequence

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
    # rerun's Rust side logs a failed file sink itself, in several lines on stderr; what
    # went wrong is reported here in one line instead (RUST_LOG set by the user wins).
    os.environ.setdefault("RUST_LOG", "off")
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


#: The last bytes of a whole .rrd: its footer's magic (rerun >= 0.23 writes it when the
#: file sink closes; a file cut short by a full disk has none).
RRD_FOOTER_MAGIC = b"RRF2FOOT"


class RrdOutput:
    """The file behind an ``rrd:`` target: locked and written under a temporary name beside
    it from its creation on, published by :meth:`finish` when rerun wrote it whole, removed
    by :meth:`abort` (at the latest when the process exits).  ``inputs``: paths it must
    never be (the trial a replay reads)."""

    def __init__(self, path: str | Path, *, overwrite: bool = False, inputs: Iterable[str | Path] = (),
                 flag: str = "--view rrd:") -> None:
        from squeezelab.outputs import OutputRefused, publish_file

        self.path = Path(path)
        if not overwrite and os.path.lexists(self.path) and flag.startswith("--view"):
            raise OutputRefused(f"{flag}{self.path}: {self.path} exists, and collect and eval never replace a "
                                "file with their view; give a new file name")
        self._cm = publish_file(self.path, overwrite=overwrite, inputs=inputs, flag=flag)
        self.tmp: Path = self._cm.__enter__()
        self.done = False
        # A run that fails before it closes its view leaves no temporary.
        atexit.register(self.abort)

    def _whole(self) -> str | None:
        """None when the temporary is a whole .rrd, else why not."""
        try:
            size = self.tmp.stat().st_size
            with open(self.tmp, "rb") as f:
                f.seek(max(0, size - 32))
                tail = f.read()
        except OSError as e:
            from squeezelab.outputs import describe_oserror

            return describe_oserror(e)
        if RRD_FOOTER_MAGIC not in tail:
            return "the file was cut short (no RRD footer)"
        return None

    def _reason(self, problem: str) -> str:
        """rerun says only that its file writer stopped; a full disk is the usual cause."""
        try:
            st = os.statvfs(self.tmp.parent)
            if st.f_bavail * st.f_frsize < (1 << 20):
                return os.strerror(errno.ENOSPC).lower()
        except OSError:
            pass
        return problem

    def finish(self, problem: str | None) -> None:
        """After the stream was flushed and disconnected: publish the file, or remove it and
        raise :class:`squeezelab.outputs.OutputWriteError` naming PATH."""
        from squeezelab.outputs import OutputWriteError

        if self.done:
            return
        problem = problem or self._whole()
        if problem is not None:
            err = OutputWriteError(f"{self.path}: could not write the rerun recording ({self._reason(problem)}); "
                                   "nothing kept under that name")
            self.abort()
            raise err
        self.done = True
        atexit.unregister(self.abort)
        self._cm.__exit__(None, None, None)          # publish (no replace unless overwrite)

    def abort(self) -> None:
        """Remove the temporary and release the lock (nothing under PATH)."""
        if self.done:
            return
        self.done = True
        atexit.unregister(self.abort)
        err = RuntimeError("aborted")
        try:
            self._cm.__exit__(RuntimeError, err, None)
        except RuntimeError:
            pass


def open_target(target: str, *, recording_id: str | None = None, overwrite: bool = False,
                inputs: Iterable[str | Path] = (), flag: str = "--view rrd:") -> tuple[Any, RrdOutput | None]:
    """A rerun RecordingStream sending to ``target`` (see :func:`parse_target`), and for
    ``rrd:PATH`` the :class:`RrdOutput` it writes (finish it after :func:`finish_stream`).
    An existing PATH is refused (:class:`squeezelab.outputs.OutputRefused`) unless ``overwrite``."""
    rr = _rr()
    kind, arg = parse_target(target)
    output = RrdOutput(arg, overwrite=overwrite, inputs=inputs, flag=flag) if kind == "rrd" else None
    try:
        stream = rr.RecordingStream(APP_ID, recording_id=recording_id or str(uuid.uuid4()))
        if kind == "rrd":
            stream.save(str(output.tmp))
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
    except BaseException as e:
        if output is not None:
            output.abort()
            if isinstance(e, (OSError, RuntimeError)) and not isinstance(e, ViewError):
                from squeezelab.outputs import write_error

                raise write_error(output.path, e, "could not start the rerun recording") from None
        raise
    return stream, output


def open_stream(target: str, *, recording_id: str | None = None):
    """A rerun RecordingStream sending to a viewer (``rerun``, ``connect:URL``); an
    ``rrd:`` target needs :func:`open_target` (its file is published at the end)."""
    if parse_target(target)[0] == "rrd":
        raise ViewError("an rrd: target is opened with open_target (it is published when finished)")
    return open_target(target, recording_id=recording_id)[0]


#: How much longer than its own timeout a flush is waited for before the stream is abandoned.
FINISH_GRACE_S = 10.0
#: Streams whose flush never returned (kept referenced: collecting one would flush it again).
_ABANDONED: list[Any] = []


def _flush_and_disconnect(stream: Any, timeout: float) -> str | None:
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


def finish_stream(stream: Any, target: str, timeout: float = 30.0) -> str | None:
    """Flush and disconnect; the first line of what went wrong (the viewer is gone, the
    disk is full), or None.  A file sink is closed (its footer written) by the disconnect.

    Done in a helper thread and waited for at most ``timeout`` + :data:`FINISH_GRACE_S`: rerun-sdk 0.47's
    flush sometimes never returns once its file writer died on a full disk (its own
    timeout notwithstanding).  Such a stream is abandoned -- its at-exit flush is
    unregistered, so the process still ends -- and reported as a problem."""
    box: dict[str, str | None] = {}

    def run() -> None:
        box["problem"] = _flush_and_disconnect(stream, timeout)

    t = threading.Thread(target=run, name="rerun-finish", daemon=True)
    t.start()
    t.join(timeout + FINISH_GRACE_S)
    if t.is_alive():
        _ABANDONED.append(stream)
        try:
            _rr().unregister_shutdown()
        except Exception:  # noqa: BLE001 - an older rerun without it: nothing more to do
            pass
        return f"rerun did not finish writing to {target} within {timeout + FINISH_GRACE_S:.0f} s"
    return box.get("problem")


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
        self.output: RrdOutput | None = None
        if stream is None:
            stream, self.output = open_target(target)
        self.stream = stream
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
        """Log what is queued, flush and close the stream; an ``.rrd`` is published under its
        name only now, whole.  One that could not be written whole (a full disk) is removed
        and raises :class:`squeezelab.outputs.OutputWriteError` naming it -- unless the run
        is already ending on another exception (then it is logged in one line, and that
        exception goes on): the trial files are written either way."""
        if self._closed:
            return
        self._closed = True
        in_flight = sys.exc_info()[1] is not None
        try:
            self._q.put(None, timeout=timeout)
        except queue.Full:
            pass
        self._thread.join(timeout)
        problem = finish_stream(self.stream, self.target, timeout)
        if self.dropped:
            log.warning("live view: %d step(s) dropped (the view could not keep up)", self.dropped)
        if self.output is not None:
            try:
                self.output.finish(problem)
            except Exception as e:  # noqa: BLE001 - OutputWriteError / OutputRefused: one line
                self.error = e
                if not in_flight:
                    raise
                log.warning("live view: %s", e)
            return
        if problem:        # e.g. the viewer went away; the trial files are written anyway
            log.warning("live view: not all of it reached %s (%s)", self.target, problem)
            if self.error is None:
                self.error = RuntimeError(problem)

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
    """The observer for ``--view TARGET`` (None for no view).  ``rrd:PATH`` locks PATH and
    refuses one that exists (:class:`squeezelab.outputs.OutputRefused`, exit 2): ``collect``
    and ``eval`` never replace a file with their view."""
    if not target:
        return None
    parse_target(target)
    return RerunObserver(target, **options)


# ---------------------------------------------------------------------------
# Replay of a recorded trial
# ---------------------------------------------------------------------------


def replay(path: str | Path, target: str, *, jpeg_quality: int | None = None,
           overwrite: bool = False) -> dict[str, Any]:
    """Log a recorded trial to ``target`` (``rerun`` / ``rrd:FILE`` / ``connect:URL``).  An
    ``rrd:FILE`` that exists is replaced only with ``overwrite`` (never the trial itself),
    and only once the new one is whole."""
    rr = _rr()
    path = Path(path)
    if parse_target(target)[0] == "rrd":           # refuse a bad FILE before reading the trial
        from squeezelab.outputs import check_not_input

        check_not_input(parse_target(target)[1], [path], "--save")
    ep = read_episode(path, images=True, extra=(TRIGGER, COMMAND_WIDTH, AGE))
    stream, output = open_target(target, recording_id=f"{path.stem}-{uuid.uuid4().hex[:8]}", overwrite=overwrite,
                                 inputs=[path], flag="--save")
    try:
        counts = _replay(rr, stream, path, ep, jpeg_quality)
    except BaseException:
        finish_stream(stream, target)
        if output is not None:
            output.abort()
        raise
    problem = finish_stream(stream, target)
    if output is not None:
        output.finish(problem)                  # OutputWriteError naming FILE, nothing under it
    elif problem:
        raise ViewError(f"the replay did not reach {target}: {problem}")
    return counts


def _replay(rr, stream: Any, path: Path, ep: Any, jpeg_quality: int | None) -> dict[str, Any]:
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
    return {"steps": n, "frames": frames, "scale_readings": int(len(ep.scale_time))}
