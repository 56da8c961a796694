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


# ---------------------------------------------------------------------------
# Test lanes (pyproject.toml's markers; docs/architecture.md, "Test lanes")
# ---------------------------------------------------------------------------

LANES = ("slow", "realtime", "e2e")


def _timeout_of(item: pytest.Item) -> float | None:
    mark = item.get_closest_marker("timeout")
    if mark is None:
        return None
    value = mark.kwargs.get("timeout", mark.args[0] if mark.args else None)
    return None if value is None else float(value)


def pytest_runtest_setup(item: pytest.Item) -> None:
    # A test allowed more than the default timeout is, by that, no fast-lane test: left in no lane
    # it would quietly make `scripts/test --fast` longer than its 3 minutes.
    default = float(item.config.getini("timeout") or 0)
    limit = _timeout_of(item)
    if default and limit is not None and limit > default and not any(item.get_closest_marker(m) for m in LANES):
        pytest.fail(f"timeout({limit:g}) is over the default {default:g} s but the test is in no lane: mark it "
                    f"{' / '.join(LANES)} (docs/architecture.md, 'Test lanes')", pytrace=False)
