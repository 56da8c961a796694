"""Helpers for the ACT tests (tests/test_act_*.py): tiny configs, a PI dataset, a tiny training.

Everything is tiny: 24x32 camera images, a model of width 32 with one layer
per stack (the ResNet18 backbone stays a real ResNet18), a few optimiser
steps.  The session-wide dataset and checkpoint built with these are the
fixtures ``act_data`` and ``act_ckpt`` in tests/conftest.py.  Nothing here
imports torch at import time: :func:`train_tiny` needs it when called.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from squeezelab.config import ACTConfig, Config, load_config

CAMERA = (24, 32)


def rig_config(camera: tuple[int, int] = CAMERA, max_duration_s: float = 20.0) -> Config:
    """The simulated rig with a tiny camera and short trials."""
    return load_config(None, overrides={"rig.camera.height": camera[0], "rig.camera.width": camera[1],
                                        "protocol.max_duration_s": max_duration_s})


def collect(out: Path, trials: int = 3, seed: int = 0, camera: tuple[int, int] = CAMERA) -> Path:
    """Collect ``trials`` PI trials into ``out`` (a second or two)."""
    from squeezelab.agents.registry import make_agent
    from squeezelab.session import run_collection

    cfg = rig_config(camera)
    asyncio.run(run_collection(cfg, make_agent("pi", cfg), out, trials=trials, bottles=None, seed=seed,
                               console=None, live=False))
    return out


def tiny(**kw) -> ACTConfig:
    return ACTConfig.tiny(**kw)


def tiny_toml(path: Path, camera: tuple[int, int] = CAMERA, **act) -> Path:
    """A config file: the simulated rig with a tiny camera, and a tiny [agents.act]."""
    cfg = tiny(**act)
    lines = ["[rig.camera]", 'driver = "sim"', f"height = {camera[0]}", f"width = {camera[1]}", "",
             "[protocol]", "max_duration_s = 12.0", "", "[agents.act]"]
    for k, v in cfg.model_dump(exclude_none=True).items():
        if isinstance(v, bool):
            v = "true" if v else "false"
        elif isinstance(v, str):
            v = f'"{v}"'
        elif isinstance(v, (tuple, list)):
            v = "[" + ", ".join(str(x) for x in v) + "]"
        lines.append(f"{k} = {v}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def train_tiny(data: Path, out: Path, **kw):
    from squeezelab.training.act import TrainOptions, train

    steps = kw.pop("steps", None)
    resume = kw.pop("resume", False)
    pretrained = kw.pop("pretrained_backbone", None)
    snapshots = tuple(kw.pop("snapshots", ()))
    return train(TrainOptions(datasets=[data], out=out, cfg=tiny(**kw), steps=steps, resume=resume,
                              pretrained_backbone=pretrained, quiet=True, snapshots=snapshots))
