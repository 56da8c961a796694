"""A few representative rows of the fault matrix (benchmarks/faults.py), for CI.

The whole matrix (about 3 minutes: real-time drivers against their fakes, signals,
SIGKILL and restart, a second writer) is ``benchmarks/faults.py``; here run the
fast in-process rows on the simulated rig, one real driver against its fake, one
signal, and -- where this process may mount a tmpfs (root, ``unshare -m``) -- the
two full-disk rows; of the other writers, a killed export, a merge met by a second
merge and a collect, and ``view --save`` on a full disk.  About 60 s.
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


@pytest.mark.realtime
@pytest.mark.timeout(120)
def test_a_cut_scale_cable_is_a_fault_at_once_and_the_run_goes_on(tmp_path: Path) -> None:
    # the real Kern driver on a pty, the rest of the rig simulated, real time
    row = faults.run_row("kern_cut", tmp_path, quick=True)
    _check(row)
    assert "port lost" in row.end_state
    assert row.detected_ms is not None and row.detected_ms < 1000      # not the 1.5 s staleness limit


@pytest.mark.realtime
@pytest.mark.timeout(120)
def test_sigterm_mid_trial_keeps_the_trial_and_exits_0(tmp_path: Path) -> None:
    row = faults.run_row("sigterm", tmp_path, quick=True)
    _check(row)
    assert row.end_state.startswith("interrupted")


@pytest.mark.e2e
@pytest.mark.timeout(120)
@pytest.mark.skipif(not _can_mount(), reason="needs root and unshare -m to mount a small tmpfs")
@pytest.mark.parametrize("name", ["disk_full_trial", "disk_full_manifest"])
def test_a_full_disk_stops_safely_and_says_what_was_lost(name: str, tmp_path: Path) -> None:
    row = faults.run_row(name, tmp_path, quick=True)
    _check(row)
    assert row.exit_code == 1


@pytest.mark.e2e
@pytest.mark.timeout(150)
@pytest.mark.parametrize("name", ["export_sigkill", "merge_second"])
def test_export_and_merge_publish_whole_or_nothing_and_refuse_a_busy_out(name: str, tmp_path: Path) -> None:
    # export killed mid-run: nothing under the final name, the next run cleans up and succeeds;
    # merge: a second merge and a collect into its --out while it runs are refused (exit 2, naming it)
    row = faults.run_row(name, tmp_path, quick=True)
    _check(row)
    if name == "export_sigkill":
        assert "nothing under the final name" in row.end_state and "rc 0" in row.end_state
    else:
        assert "second merge: rc 2, names the holder" in row.end_state
        assert "collect: rc 2, names the holder" in row.end_state


@pytest.mark.e2e
@pytest.mark.timeout(120)
@pytest.mark.skipif(not _can_mount(), reason="needs root and unshare -m to mount a small tmpfs")
def test_view_save_on_a_full_disk_is_one_line_and_leaves_no_rrd(tmp_path: Path) -> None:
    row = faults.run_row("view_disk_full", tmp_path, quick=True)
    _check(row)
    assert row.exit_code == 1 and "trial.rrd" in row.end_state
