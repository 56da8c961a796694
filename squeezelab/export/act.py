"""Export trials in the layout the original ACT loader reads (``squeezelab export --format act``).

tonyzhaozh/act ``utils.py`` opens ``episode_{i}.hdf5`` for ``i`` in ``range(num_episodes)``
(no zero padding, no gaps), reads the root attribute ``sim``, ``/observations/qpos``,
``/observations/qvel`` (read though never used: missing = KeyError),
``/observations/images/<cam>`` and ``/action``, and stacks every episode in
``get_norm_stats`` with ``torch.stack`` -- so every episode must have the same length.
squeezelab's own files have zero-padded names, no ``qvel`` and lengths that differ.

Each exported file has:

* ``/observations/qpos`` (T, 13) float32, ``/observations/qvel`` (T, 13) float32 zeros,
  ``/observations/images/wrist`` (T, H, W, 3) uint8 (chunks of one frame, uncompressed as
  ACT's own files), ``/action`` (T, 1) float32;
* ``/observations/is_pad`` (T,) bool: True for the steps added to reach the common length;
* ``/observations/pressure``, ``/time``, ``/phase`` for reference (ACT ignores them);
* root attributes: ``sim`` (see below), ``rig_sim`` (the trial's own flag), ``valid_steps``,
  ``length_mode``, the source file, trial, bottle, agent, complete, stop reason and σ.

Equal lengths (``--act-length``):

* ``pad`` (default): every episode is padded to the longest.  A padded step repeats the
  last recorded observation (qpos, image, pressure) with action 0 (no gripper move: the
  rig holds the squeeze at the end of a trial) and ``/time`` continuing at the control
  rate; ``is_pad`` marks it.  ACT's loader does not read ``is_pad``: it trains on padded
  steps as if recorded (holding still).  No recorded step is lost.
* ``cut``: every episode is cut to the shortest; the ends of the longer trials are dropped
  and nothing is invented.

``sim``: ACT's loader uses it only to choose the action alignment -- ``sim = True``
takes ``/action[start_ts:]``, ``False`` shifts by one step for ALOHA's real robots, whose
recorded action is the leader arm's position one step later.  squeezelab's
``/action[k]`` is the move computed from observation ``k`` on the simulated and the
real rig alike, so ``sim`` is written True; the trial's own flag is kept in ``rig_sim``.

ACT's own training script also hard-codes a 14-d state and action (``state_dim = 14``,
``nn.Linear(14, ...)``); training it on a 13-d state and 1-d action needs those edits.
The loader itself does not care.  No filtering happens in ACT: only complete trials are
exported unless ``--include-incomplete``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from squeezelab import __version__
from squeezelab.episodes import (
    ACT_IS_PAD, ACT_QVEL, ACTION, IMAGE_CAM, PHASE, PRESSURE, QPOS, STATE_DIM, TIME, read_episode,
)
from squeezelab.export import (
    ExportError, check_finite, finite_or_none, h5_file, one_value, output_folder, trials_to_export, write_json,
)
from squeezelab.metrics import sigma

QVEL = ACT_QVEL
IS_PAD = ACT_IS_PAD
LENGTH_MODES = ("pad", "cut")


def act_name(i: int) -> str:
    """ACT's file name: ``episode_{i}.hdf5``, no zero padding."""
    return f"episode_{i}.hdf5"


@dataclass
class ActExport:
    out: Path
    episodes: int
    length: int
    mode: str
    padded_steps: int
    dropped_steps: int
    exported: list[Path] = field(default_factory=list)
    left_out: list[tuple[Path, str]] = field(default_factory=list)
    seconds: float = 0.0


def _fit(x: np.ndarray, length: int, fill_last: bool) -> np.ndarray:
    """``x`` cut or padded along the first axis to ``length`` (padding repeats the last
    row when ``fill_last``, else zeros)."""
    n = len(x)
    if n >= length:
        return x[:length]
    pad_shape = (length - n,) + x.shape[1:]
    tail = np.broadcast_to(x[-1], pad_shape) if fill_last and n else np.zeros(pad_shape, x.dtype)
    return np.concatenate([x, tail.astype(x.dtype)], axis=0)


def export_act(
    inputs: Iterable[str | Path],
    out: str | Path,
    *,
    length: str = "pad",
    include_incomplete: bool = False,
    overwrite: bool = False,
    progress: Callable[[int, int, Path], None] | None = None,
) -> ActExport:
    if length not in LENGTH_MODES:
        raise ExportError(f"--act-length must be one of {', '.join(LENGTH_MODES)}, not {length!r}")
    t_start = time.perf_counter()
    inputs = [inputs] if isinstance(inputs, (str, Path)) else list(inputs)
    with output_folder(out, overwrite=overwrite, inputs=inputs) as root:
        refs, left_out = trials_to_export(inputs, include_incomplete)
        rate = one_value(refs, "control rate", lambda r: r.rate_hz)
        image_shape = one_value(refs, "camera size", lambda r: r.image_shape)
        steps = [r.steps for r in refs]
        T = max(steps) if length == "pad" else min(steps)
        padded = sum(T - s for s in steps if s < T)
        dropped = sum(s - T for s in steps if s > T)
        index = []
        for i, r in enumerate(refs):
            if progress is not None:
                progress(i, len(refs), r.path)
            ep = read_episode(r.path, images=image_shape is not None)
            check_finite(r.path, **{QPOS: ep.qpos, ACTION: ep.action})
            n = len(ep.time)
            is_pad = np.zeros(T, dtype=bool)
            is_pad[min(n, T):] = True
            qpos = _fit(ep.qpos.astype(np.float32), T, fill_last=True)
            action = _fit(ep.action.astype(np.float32), T, fill_last=False)
            t = ep.time.astype(np.float64)
            if n < T:
                t = np.concatenate([t, t[-1] + np.arange(1, T - n + 1) / rate])
            t = t[:T]
            with h5_file(root / act_name(i), "w") as f:
                f.create_dataset(QPOS, data=qpos)
                f.create_dataset(QVEL, data=np.zeros((T, STATE_DIM), np.float32))
                f.create_dataset(ACTION, data=action)
                if image_shape is not None:
                    h, w = image_shape
                    ds = f.create_dataset(f"observations/images/{IMAGE_CAM}", shape=(T, h, w, 3), dtype=np.uint8,
                                          chunks=(1, h, w, 3))
                    ds[:min(n, T)] = ep.images[:T]
                    if n < T:
                        ds[n:] = ep.images[-1]
                f.create_dataset(IS_PAD, data=is_pad)
                f.create_dataset(PRESSURE, data=_fit(ep.pressure, T, fill_last=True))
                f.create_dataset(TIME, data=t)
                if ep.phase is not None:
                    f.create_dataset(PHASE, data=_fit(ep.phase, T, fill_last=True))
                a = r.attrs
                s = finite_or_none(sigma(ep.time, ep.pressure))
                attrs = {
                    "sim": True, "rig_sim": bool(a.get("sim", False)), "valid_steps": min(n, T),
                    "recorded_steps": n, "length_mode": length, "source_file": str(r.path.resolve()),
                    "trial": a.get("trial", -1), "bottle": a.get("bottle", -1), "agent": str(a.get("agent", "?")),
                    "complete": bool(a.get("complete", False)), "stop_reason": str(a.get("stop_reason", "?")),
                    "sigma_pa": float("nan") if s is None else s, "rate_hz": rate,
                    "software_version": __version__,
                }
                for k, v in attrs.items():
                    f.attrs[k] = v
            index.append({"file": act_name(i), "source_file": str(r.path.resolve()), "recorded_steps": n,
                          "valid_steps": min(n, T), "agent": str(r.attrs.get("agent", "?")),
                          "trial": r.attrs.get("trial"), "sigma_pa": s})
        write_json(root / "export.json", {
            "format": "act (tonyzhaozh/act utils.py)", "software_version": __version__,
            "num_episodes": len(refs), "episode_len": T, "length_mode": length,
            "camera_names": [IMAGE_CAM] if image_shape is not None else [],
            "state_dim": STATE_DIM, "action_dim": 1, "padded_steps": padded, "dropped_steps": dropped,
            "episodes": index, "left_out": [{"file": str(p), "reason": why} for p, why in left_out],
        }, indent=1, default=lambda o: o.item() if hasattr(o, "item") else str(o))
    return ActExport(out=Path(out), episodes=len(refs), length=T, mode=length, padded_steps=padded,
                     dropped_steps=dropped, exported=[r.path for r in refs], left_out=left_out,
                     seconds=time.perf_counter() - t_start)
