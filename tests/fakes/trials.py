"""Trial files written through the schema's own writer, for the scoring tests (and anyone else's).

:func:`write_trial` writes one trial with the given ``/time`` and
``/observations/pressure`` (and scale readings) through
:class:`squeezelab.episodes.EpisodeWriter`; :func:`steps` is a control-rate time base.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from squeezelab.episodes import STATE_DIM, TRAINED_ON, EpisodeWriter, StepRecord

RATE = 15.0


def write_trial(path: Path, time: Sequence[float], pressure: Sequence[float], *,
                scale_time: Sequence[float] = (), scale_weight: Sequence[float] = (),
                agent: str = "pi", complete: bool = True, stop_reason: str = "scale",
                trained_on: str | None = None, gripper: bool = True, trial: int = 0) -> Path:
    """Write one trial through the real EpisodeWriter (the schema's own writer)."""
    attrs = {"sim": True, "agent": agent, "p_rest": 101_000.0, "p_init": 101_500.0, "setpoint": 102_200.0,
             "bottle": 0, "trial": trial, "config": "{}"}
    if trained_on is not None:
        attrs[TRAINED_ON] = trained_on
    w = EpisodeWriter(path, attrs, image_shape=None, with_gripper=gripper)
    for k, (t, p) in enumerate(zip(time, pressure)):
        w.append(StepRecord(
            t=float(t), phase=1, qpos=np.full(STATE_DIM, 50.0 - 0.5 * t, np.float32) if gripper else None, image=None,
            pressure=float(p), ages=(0.0, 0.0, 0.0, 0.0), action=-0.04 if gripper else None,
            agent_action=-0.04 if gripper else None, command_width=50.0 - 0.5 * t if gripper else None,
            tick=k, scheduled=float(t), actual=float(t), compute=0.001,
        ))
    w.add_scale(list(scale_time), list(scale_weight), [True] * len(scale_time))
    w.finish(stop_reason, complete)
    return w.wait()


def steps(duration: float, rate: float = RATE) -> np.ndarray:
    return np.arange(int(round(duration * rate)) + 1) / rate
