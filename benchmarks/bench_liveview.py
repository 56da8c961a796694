"""The rerun live view's cost per control step, at 72x96 and 340x480 frames.

For each frame size, N steps (rendered-like frames, full StepRecords) go through
:class:`squeezelab.liveview.RerunObserver` saving to an .rrd in a temporary folder:

* loop thread: the time ``observer.step(rec)`` takes on the caller's thread -- what the
  control loop pays (p50, p99, max);
* view thread: the time the background thread spends logging one step (scalars, tactile,
  image), raw images and JPEG-compressed -- it must stay well under the 66.7 ms control
  period or steps are dropped from the view;
* inline: the same logging done on the caller's thread, for comparison (what the loop
  would pay without the queue and thread);
* loop: a bare 30 Hz loop on the wall clock (sleep, then spin to the deadline, as the
  real-time clock does) handing each step to the observer, against the same loop without
  it, twice each: how late it wakes while the view thread works.

With ``--realtime S`` it also runs `collect --agent pi --realtime` for about S seconds of
control with and without ``--view rrd:FILE`` at each size and reports the deadline
accuracy (p99 |actual - scheduled|) and overruns from the trial files.

    .venv/bin/python benchmarks/bench_liveview.py [--steps 600] [--jitter 300] [--realtime 0]
"""

from __future__ import annotations

import argparse
import asyncio
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from squeezelab.episodes import STATE_DIM, StepRecord
from squeezelab.export.samples import frame
from squeezelab.liveview import RerunObserver

SIZES = ((72, 96), (340, 480))


def _records(n: int, h: int, w: int) -> list[StepRecord]:
    rng = np.random.default_rng(0)
    frames = [frame(k, h, w) for k in range(16)]
    out = []
    for k in range(n):
        q = rng.normal(0, 1, STATE_DIM).astype(np.float32)
        out.append(StepRecord(t=k / 15, phase=1, qpos=q, image=frames[k % 16], pressure=101_000 + rng.normal(0, 30),
                              ages=(0.01, 0.02, 0.03, 0.04), action=-0.05, agent_action=-0.05, command_width=40.0,
                              tick=k, scheduled=k / 15, actual=k / 15, compute=1e-3, trigger=0.4))
    return out


def _ms(x) -> str:
    x = np.asarray(x) * 1e3
    return f"p50 {np.percentile(x, 50):7.3f}  p99 {np.percentile(x, 99):7.3f}  max {x.max():7.3f} ms"


def bench(tmp: Path, n: int, h: int, w: int, jpeg: int | None, pace_s: float) -> None:
    recs = _records(n, h, w)
    attrs = {"trial": 0, "agent": "pi", "bottle": 0, "p_rest": 101_000.0, "setpoint": 102_200.0, "p_init": 101_900.0}
    obs = RerunObserver(f"rrd:{tmp / f'live_{h}x{w}_{jpeg}.rrd'}", jpeg_quality=jpeg)
    obs.trial_started(attrs)
    caller = []
    for rec in recs:
        t0 = time.perf_counter()
        obs.step(rec)
        caller.append(time.perf_counter() - t0)
        if pace_s:
            time.sleep(pace_s)
    t0 = time.perf_counter()
    obs.close()
    drain = time.perf_counter() - t0
    size = (tmp / f"live_{h}x{w}_{jpeg}.rrd").stat().st_size
    label = f"{h}x{w} {'raw ' if jpeg is None else f'jpeg{jpeg}'}"
    print(f"{label}  loop thread: {_ms(caller)}")
    print(f"{' ' * len(label)}  view thread: {1e3 * obs.busy_s / max(obs.logged, 1):7.3f} ms/step, "
          f"dropped {obs.dropped}/{n}, close {drain:.2f} s, .rrd {size / n / 1024:.1f} KiB/step")

    # inline: the same calls on this thread
    inline_obs = RerunObserver(f"rrd:{tmp / f'inline_{h}x{w}_{jpeg}.rrd'}", jpeg_quality=jpeg)
    inline_obs._log_start(attrs)
    inline = []
    for rec in recs:
        t0 = time.perf_counter()
        inline_obs._log_step(rec)
        inline.append(time.perf_counter() - t0)
    inline_obs.close()
    print(f"{' ' * len(label)}  inline (no thread): {_ms(inline)}")


def jitter(tmp: Path, n: int, h: int, w: int, view: bool, hz: float = 30.0) -> str:
    """A bare loop on the wall clock (sleep to 2 ms before each deadline, then spin, like
    squeezelab.clock.RealtimeClock) that hands each step to the observer when ``view``:
    how late it wakes, with and without the view thread working beside it."""
    import sys

    sys.setswitchinterval(1e-4)                     # as the real-time clock sets it
    recs = _records(n, h, w)
    obs = RerunObserver(f"rrd:{tmp / f'jitter_{h}x{w}.rrd'}") if view else None
    if obs is not None:
        obs.trial_started({"p_rest": 101_000.0, "setpoint": 102_200.0})
    late = []
    t0 = time.perf_counter() + 0.05
    for k, rec in enumerate(recs):
        deadline = t0 + k / hz
        while (rem := deadline - time.perf_counter()) > 0:
            if rem > 0.003:
                time.sleep(rem - 0.002)
        late.append(time.perf_counter() - deadline)
        if obs is not None:
            obs.step(rec)
    if obs is not None:
        obs.close()
    return (f"{h}x{w} {'view ' if view else 'plain'} loop at {hz:g} Hz, {n} ticks: late {_ms(late)}"
            + (f", view dropped {obs.dropped}" if obs is not None else ""))


def realtime(tmp: Path, seconds: float, h: int, w: int, view: bool) -> str:
    from squeezelab.agents.registry import make_agent
    from squeezelab.config import load_config
    from squeezelab.episodes import TIMING_ACTUAL, TIMING_SCHEDULED, list_episodes
    from squeezelab.liveview import open_view
    from squeezelab.session import run_collection

    import h5py

    cfg = load_config(None, overrides={"rig.clock": "realtime"},
                      sets=[f"rig.camera.height={h}", f"rig.camera.width={w}"])
    out = tmp / f"rt_{h}x{w}_{view}"
    obs = open_view(f"rrd:{tmp / f'rt_{h}x{w}.rrd'}") if view else None
    trials = max(1, int(round(seconds / 17)))
    try:
        outcome = asyncio.run(run_collection(cfg, make_agent("pi", cfg), out, trials=trials, bottles=None,
                                             console=None, live=False, observer=obs))
    finally:
        if obs is not None:
            obs.close()
    err = []
    for p in list_episodes(out):
        with h5py.File(p, "r") as f:
            err.append(np.abs(f[TIMING_ACTUAL][...] - f[TIMING_SCHEDULED][...]))
    e = np.concatenate(err) * 1e3
    dropped = f", view dropped {obs.dropped}" if obs is not None else ""
    return (f"{h}x{w} {'view ' if view else 'plain'}: {len(e)} ticks, |actual - scheduled| p50 "
            f"{np.percentile(e, 50):.3f} p99 {np.percentile(e, 99):.3f} max {e.max():.3f} ms, "
            f"overruns {outcome.overruns}{dropped}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=600, help="steps per measurement")
    ap.add_argument("--pace", type=float, default=0.0,
                    help="sleep this many s between steps (0: as fast as possible, the worst case for the queue)")
    ap.add_argument("--jitter", type=int, default=300, help="ticks of the bare 30 Hz loop per run (0: skip)")
    ap.add_argument("--realtime", type=float, default=0.0, help="also run real-time collects of about S seconds")
    a = ap.parse_args()
    import rerun

    print(f"rerun-sdk {rerun.__version__}; {a.steps} steps per line; the control period is 66.7 ms")
    tmp = Path(tempfile.mkdtemp(prefix="bench_liveview."))
    try:
        for h, w in SIZES:
            for jpeg in (None, 75):
                bench(tmp, a.steps, h, w, jpeg, a.pace)
        if a.jitter > 0:
            for h, w in SIZES:
                for view in (False, True, False, True):
                    print(jitter(tmp, a.jitter, h, w, view))
        if a.realtime > 0:
            for h, w in SIZES:
                for view in (False, True):
                    print(realtime(tmp, a.realtime, h, w, view))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
