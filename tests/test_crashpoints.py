"""A bounded sample of the crash-point sweep (benchmarks/crashpoints.py), for CI.

The whole sweep (every write-family call of a short collect, of the recovery after it,
and of a checkpoint save; tens of minutes) is the benchmark; here a few evenly spaced
points per scenario: the process is killed by strace at that system call, started
again, and the result checked by the sweep's own reader (h5py, json, torch.load;
never squeezelab's).  Every point must be clean: 0 inconsistent, 0 lost, 0 blocked.
About 2 minutes on 2 cores.  Needs strace (scripts/test installs it).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("squeezelab_crashpoints", ROOT / "benchmarks" / "crashpoints.py")
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


cp = _load()
_WHY = cp.strace_ok()
needs_strace = pytest.mark.skipif(bool(_WHY), reason=f"the crash-point sweep needs strace: {_WHY}")


def _clean(sweep, summary) -> None:
    bad = [r for r in sweep.results if r.outcome != "clean"]
    assert not bad, "\n".join(f"{r.scenario} [{r.leftover}] call {r.point} {r.what} (killed at {r.hit}): "
                              f"{r.outcome}: {'; '.join(r.problems)}" for r in bad)
    assert summary.tried > 0 and summary.tried - summary.not_reached > 0, summary
    assert summary.counts["clean"] == summary.tried


@needs_strace
@pytest.mark.e2e
@pytest.mark.parametrize("scenario,k", [
    pytest.param("collect", 4, marks=pytest.mark.timeout(90)),          # ~20 s on a loaded 2-core machine
    pytest.param("recovery", 4, marks=pytest.mark.timeout(120)),        # ~30 s
    pytest.param("checkpoint", 1, marks=[pytest.mark.timeout(240), pytest.mark.slow]),   # ~60 s: a training
])
def test_a_sample_of_crash_points_is_clean(scenario: str, k: int, tmp_path: Path) -> None:
    sweep = cp.Sweep(tmp_path, k, verbose=False)
    summary = getattr(sweep, f"run_{scenario}")()
    assert summary.calls >= summary.in_scope > 0
    _clean(sweep, summary)


# ---------------------------------------------------------------------------
# The sweep's own parts: what it counts and what its reader refuses (no strace needed)
# ---------------------------------------------------------------------------

_LOG = """\
100   write(1<pipe:[7]>, "unknown\\n", 8) = 8
101   ftruncate(6</w/run/.ds.lock>, 0) = 0
101   pwrite64(6</w/run/.ds.lock>, "pid 101"..., 118, 0) = 118
102   pwrite64(7</w/run/ds/.episode_0001.hdf5.partial>, "\\211HDF"..., 48, 0) = 48
101   write(8</w/run/ds/.manifest.json.tmp>, "{"..., 801) = 801
102   pwrite64(7</w/run/ds/.episode_0001.hdf5.partial>, "OHDR"..., 489, 48 <unfinished ...>
101   rename("/w/run/ds/.manifest.json.tmp", "/w/run/ds/manifest.json") = 0
102   <... pwrite64 resumed>) = 489
102   link("/w/run/ds/.episode_0001.hdf5.partial", "/w/run/ds/episode_0001.hdf5") = 0
101   renameat2(AT_FDCWD, "/w/run/.x.1.partial", AT_FDCWD, "/w/run/x", RENAME_NOREPLACE) = 0
"""


def test_strace_log_parsing_and_per_thread_counting() -> None:
    calls = cp.parse_strace(_LOG)
    assert [c.name for c in calls] == ["write", "ftruncate", "pwrite64", "pwrite64", "write", "pwrite64", "rename",
                                       "link", "renameat2"]
    assert calls[6].paths == ("/w/run/ds/.manifest.json.tmp", "/w/run/ds/manifest.json")
    assert calls[8].paths == ("/w/run/.x.1.partial", "/w/run/x")
    stable = {p for c in calls for p in c.paths} - {"/w/run/.x.1.partial"}
    pts = cp.make_points("collect", calls, stable, "/w/run", 1, len(calls))
    assert len(pts) == 8                      # the pipe write is outside the work folder
    by = {p.call: p for p in pts}
    # -P PATH: strace counts the calls on that path only, per thread
    assert by[4].path == "/w/run/ds/.episode_0001.hdf5.partial" and by[4].when == 1 and by[4].reachable
    assert by[6].when == 2 and by[5].when == 1 and by[5].path == "/w/run/ds/.manifest.json.tmp"
    # an unstable first path: the stable second one names the point (strace 6.1's -P compares only
    # the first path of rename, both of renameat2)
    assert by[9].path == "/w/run/x"
    assert by[7].path == "/w/run/ds/.manifest.json.tmp" and by[7].when == 1
    # counted over all paths (no stable path): another thread's first write comes first
    nopath = cp.make_points("collect", calls, set(), "/w/run", 1, len(calls))
    w = next(p for p in nopath if p.call == 5)
    assert w.path is None and w.when == 1 and not w.reachable and "thread 100" in w.shadow
    assert [p.call for p in cp.sample(pts, 3)] == [2, 6, 9]
    assert cp.parse_calls("3,7-9") == {3, 7, 8, 9}


def _trial(path: Path, *, shift_twice: bool = False, short_images: bool = False, stream_off: float = 0.0) -> None:
    t = np.arange(30) / 15.0
    origin = 13.0
    with h5py.File(path, "w") as f:
        f["time"] = t - (origin if shift_twice else 0.0)
        f["phase"] = np.ones(30, np.int8)
        f["timing/scheduled"] = t
        f["timing/actual"] = t + 0.001
        f["observations/qpos"] = np.zeros((30, 13), np.float32)
        f["observations/images/wrist"] = np.zeros((29 if short_images else 30, 4, 4, 3), np.uint8)
        f["scale/time"] = np.linspace(0.1, 1.8, 5) + stream_off
        f["scale/weight"] = np.zeros(5)
        f["bottle/time"] = np.linspace(0.0, 1.9, 9)
        f["bottle/pressure"] = np.zeros(9)
        f.attrs["complete"] = True
        f.attrs["duration_s"] = float(t[-1])


def test_the_independent_reader_finds_what_the_issue_found(tmp_path: Path) -> None:
    import json

    ds = tmp_path / "ds"
    ds.mkdir()
    _trial(ds / "episode_0000.hdf5")
    (ds / "manifest.json").write_text(json.dumps({"trials": [{"file": "episode_0000.hdf5", "complete": True}]}))
    (ds / ".lock").write_text("")
    probs, _ = cp.check_dataset(ds)
    assert probs == []

    _trial(ds / "episode_0000.hdf5", shift_twice=True)
    probs, _ = cp.check_dataset(ds)
    assert any("applied twice" in p for p in probs) and any("one column shifted" in p for p in probs)

    _trial(ds / "episode_0000.hdf5", short_images=True)
    assert any("/observations/images/wrist has 29 rows for 30 steps" in p for p in cp.check_dataset(ds)[0])

    _trial(ds / "episode_0000.hdf5", stream_off=13.0)
    assert any("/scale/time spans" in p for p in cp.check_dataset(ds)[0])

    _trial(ds / "episode_0000.hdf5")
    (ds / ".episode_0001.hdf5.partial").write_bytes(b"")
    (ds / "lost+found").mkdir()
    import os

    os.link(ds / "episode_0000.hdf5", ds / "lost+found" / "episode_0000.hdf5.partial")
    (ds / "manifest.json").write_text(json.dumps({"trials": [{"file": "episode_0000.hdf5", "complete": False},
                                                             {"file": "episode_0003.hdf5", "complete": True}]}))
    probs = cp.check_dataset(ds)[0]
    assert any("left behind: .episode_0001.hdf5.partial" in p for p in probs)
    assert any("second name of the finished episode_0000.hdf5" in p for p in probs)
    assert any("complete=False, the file says True" in p for p in probs)
    assert any("listed, no file: ['episode_0003.hdf5']" in p for p in probs)


def test_the_checkpoint_reader_recomputes_the_weights_hash(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    import json

    w = {"b": torch.arange(6, dtype=torch.float32).reshape(2, 3), "a": torch.ones(2, dtype=torch.float16)}
    ident = cp.weights_sha256(w)[:12]
    p = tmp_path / "last.pt"
    torch.save({"format": "squeezelab-act", "meta": json.dumps({"checkpoint_id": ident, "step": 4}), "weights": w}, p)
    assert cp.check_checkpoint(p)[0] == ""
    w["b"][0, 0] = 7.0
    torch.save({"format": "squeezelab-act", "meta": json.dumps({"checkpoint_id": ident, "step": 4}), "weights": w}, p)
    assert "is not its checkpoint_id" in cp.check_checkpoint(p)[0]
    p.write_bytes(p.read_bytes()[:1000])
    assert "does not load" in cp.check_checkpoint(p)[0]
    # the sweep's hash is squeezelab's (reimplemented there, compared here)
    from squeezelab.agents.act.checkpoint import weights_id

    assert weights_id(w) == cp.weights_sha256(w)[:len(weights_id(w))]
