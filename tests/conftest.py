"""Shared fixtures: small, fast configs of the simulated rig; the ACT tests' dataset and checkpoint."""

from __future__ import annotations

from pathlib import Path

import pytest

import netguard
from squeezelab.config import Config, load_config


def pytest_configure(config: pytest.Config) -> None:
    # No test may reach an address off this machine (tests/netguard.py).
    netguard.install()


@pytest.fixture
def sim_cfg() -> Config:
    """The shipped simulated rig, without the camera (fast)."""
    return load_config(None, overrides={"rig.camera": {"driver": "none"}})


@pytest.fixture
def sim_cfg_camera() -> Config:
    """The shipped simulated rig with its (small) camera."""
    return load_config(None)


# ---------------------------------------------------------------------------
# The ACT tests' session-wide dataset and checkpoint (helpers: tests/fakes/act.py)
# ---------------------------------------------------------------------------


@pytest.fixture(scope="session")
def act_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three complete PI trials with 24x32 images."""
    from fakes.act import collect

    return collect(tmp_path_factory.mktemp("act_data") / "pi")


@pytest.fixture(scope="session")
def act_ckpt(act_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint folder trained for a few steps on :func:`act_data` (tests must not modify it)."""
    pytest.importorskip("torch")
    from fakes.act import train_tiny

    out = tmp_path_factory.mktemp("act_ckpt") / "ckpt"
    train_tiny(act_data, out, steps=4, val_every=2, save_every=2)
    return out
