"""Small synthetic trial files, written through :class:`squeezelab.episodes.EpisodeWriter`,
for the export, merge and live-view tests and benchmarks: any length, camera size,
agent, completeness or rig name, in well under a second (no simulator run).

The values follow a trial's shape (a pressure settling near its setpoint, an opening
closing slowly, a scale filling, frames that change from step to step) so that the
exports' statistics and the video's frame order can be checked against them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from squeezelab.episodes import (
    STATE_DIM, EpisodeWriter, StepRecord, episode_name, manifest_entry, read_manifest, write_manifest,
)
from squeezelab.metrics import sigma


def frame(k: int, h: int, w: int) -> np.ndarray:
    """A frame whose content encodes ``k``: a bright bar that moves one column per step
    over a gradient, so neighbouring frames differ and a decoded frame can be placed."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.linspace(20, 120, w, dtype=np.uint8)[None, :]
    img[..., 1] = np.linspace(40, 160, h, dtype=np.uint8)[:, None]
    img[..., 2] = 90
    col = (k * 3) % w
    img[:, max(0, col - 2):col + 2, :] = 230
    return img


def write_trial(folder: str | Path, index: int, *, steps: int = 40, image_shape: tuple[int, int] | None = (24, 32),
                agent: str = "pi", complete: bool = True, bottle: int = 0, rig: str = "sim",
                trigger: bool = False, seed: int = 0, rate_hz: float = 15.0, schema_version: int | None = None,
                squeeze_steps: int = 3, update_manifest: bool = True) -> Path:
    """Write ``folder/episode_{index:04d}.hdf5`` (and its manifest entry); return its path."""
    folder = Path(folder)
    rng = np.random.default_rng([seed, index])
    p_rest = 101_900.0 + 10 * index
    setpoint = p_rest + 1200.0
    attrs: dict[str, Any] = {
        "sim": True, "agent": agent, "p_rest": p_rest, "p_init": p_rest + 900.0, "setpoint": setpoint,
        "bottle": bottle, "trial": index, "trial_in_bottle": index + 1, "seed": seed, "rate_hz": rate_hz,
        "config": json.dumps({"rig": {"name": rig}, "protocol": {"rate_hz": rate_hz}}),
    }
    path = folder / episode_name(index)
    w = EpisodeWriter(path, attrs, image_shape=image_shape, with_trigger=trigger, flush_every=16)
    dt = 1.0 / rate_hz
    t0 = 100.0 + 50 * index
    width = 42.0
    t_origin = t0 + squeeze_steps * dt
    for k in range(steps):
        t = t0 + k * dt
        phase = 0 if k < squeeze_steps else 1
        p = setpoint - 800.0 * np.exp(-k / 8.0) + rng.normal(0, 20.0)
        move = -0.04 + rng.normal(0, 0.01)
        width += move
        qpos = np.zeros(STATE_DIM, np.float32)
        qpos[0] = width
        qpos[1:] = rng.normal(0, 0.2, STATE_DIM - 1) + np.tile([0.0, 0.0, 3.0], 4)
        w.append(StepRecord(
            t=t, phase=phase, qpos=qpos, image=frame(k, *image_shape) if image_shape else None, pressure=p,
            ages=(0.01, 0.02, 0.03, 0.04), action=move, agent_action=move * 1.1, command_width=width,
            tick=k, scheduled=t, actual=t + 1e-4, compute=1e-3,
            trigger=0.5 + 0.01 * k if trigger else None))
        if k % 4 == 0:
            w.add_scale([t], [0.08 * k], [True])
        w.add_pressure([t - 0.01, t], [p - 3, p])
    w.finish("scale" if complete else "interrupted", complete, t_origin=t_origin, overruns=0)
    w.wait()
    if schema_version is not None:
        import h5py

        with h5py.File(path, "r+") as f:
            f.attrs["schema_version"] = schema_version
    if update_manifest:
        from squeezelab.episodes import read_episode

        m = read_manifest(folder)
        if not any(r.get("first_trial") == index for r in m["runs"]) and not m["runs"]:
            m["runs"].append({"agent": agent, "seed": seed, "trials": None, "sim": True, "first_trial": index})
        ep = read_episode(path, gripper=False)
        m["trials"].append(manifest_entry(path, ep.attrs, len(ep.time), sigma(ep.time, ep.pressure)))
        write_manifest(folder, m)
    return path


def write_dataset(folder: str | Path, n: int = 3, *, first: int = 0, lengths: list[int] | None = None,
                  **kw: Any) -> list[Path]:
    """``n`` trials (``lengths`` steps each, default 40, 45, 50, ...) in ``folder``."""
    lengths = lengths or [40 + 5 * i for i in range(n)]
    return [write_trial(folder, first + i, steps=lengths[i], **kw) for i in range(n)]
