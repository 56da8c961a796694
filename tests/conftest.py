"""Shared fixtures: small, fast configs of the simulated rig."""

from __future__ import annotations

import pytest

from squeezelab.config import Config, load_config


@pytest.fixture
def sim_cfg() -> Config:
    """The shipped simulated rig, without the camera (fast)."""
    return load_config(None, overrides={"rig.camera": {"driver": "none"}})


@pytest.fixture
def sim_cfg_camera() -> Config:
    """The shipped simulated rig with its (small) camera."""
    return load_config(None)
