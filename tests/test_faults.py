"""A few representative rows of the fault matrix (benchmarks/faults.py), for CI.

The whole matrix (about 3 minutes: real-time drivers against their fakes, signals,
SIGKILL and restart, a second writer) is ``benchmarks/faults.py``; here run the
fast in-process rows on the simulated rig, one real driver against its fake, one
signal, and -- where this process may mount a tmpfs (root, ``unshare -m``) -- the
two full-disk rows.  About 35 s.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("squeezelab_faults", ROOT / "benchmarks" / "faults.py")
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


faults = _load()


def _can_mount() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    r = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=64k none /mnt"], check=False,
                       capture_output=True, timeout=30)
    return r.returncode == 0


def _check(row) -> None:
    assert row.passed, f"{row.name}: {row.error or ''} {row.end_state} | {row.files} | lost {row.lost} | " \
                       f"exit {row.exit_code} | {row.notes}"


@pytest.mark.parametrize("name", ["ble_drop", "stale_scale", "trigger_unplugged", "policy_exception", "policy_nan"])
def test_simulated_device_and_policy_faults_end_safe_and_lose_nothing(name: str, tmp_path: Path) -> None:
    row = faults.run_row(name, tmp_path, quick=True)
    _check(row)
    assert row.end_state.startswith("fault")
    assert "released" in row.end_state and "upright, placed, open" in row.end_state
    assert row.detected_ms is not None and row.detected_ms >= 0


@pytest.mark.timeout(120)
def test_a_cut_scale_cable_is_a_fault_at_once_and_the_run_goes_on(tmp_path: Path) -> None:
    # the real Kern driver on a pty, the rest of the rig simulated, real time
    row = faults.run_row("kern_cut", tmp_path, quick=True)
    _check(row)
    assert "port lost" in row.end_state
    assert row.detected_ms is not None and row.detected_ms < 1000      # not the 1.5 s staleness limit


@pytest.mark.timeout(120)
def test_sigterm_mid_trial_keeps_the_trial_and_exits_0(tmp_path: Path) -> None:
    row = faults.run_row("sigterm", tmp_path, quick=True)
    _check(row)
    assert row.end_state.startswith("interrupted")


@pytest.mark.timeout(120)
@pytest.mark.skipif(not _can_mount(), reason="needs root and unshare -m to mount a small tmpfs")
@pytest.mark.parametrize("name", ["disk_full_trial", "disk_full_manifest"])
def test_a_full_disk_stops_safely_and_says_what_was_lost(name: str, tmp_path: Path) -> None:
    row = faults.run_row(name, tmp_path, quick=True)
    _check(row)
    assert row.exit_code == 1
