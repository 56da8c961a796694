"""Crash recovery is idempotent and a trial file is consistent or refused (issue 24, part 2).

The crashed states are made the way a killed writer leaves them: a real
:class:`EpisodeWriter` writes the ``.partial`` (a copy taken after its last flush is
what SIGKILL leaves), and each step of the finishing sequence (the ``.finishing``
file, its ``finalised`` flag, the link, the unlinks) is stopped at.  Other tests run
the writer or the recovery in a subprocess and SIGKILL it at its n-th write-family
call.  Results are checked with h5py alone (:func:`verify`), not with squeezelab's
reader.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from squeezelab import episodes as E
from squeezelab.dataset import Dataset, DatasetBusy
from squeezelab.episodes import EpisodeError, EpisodeWriter, StepRecord, check_trial_file, read_episode
from squeezelab.outputs import OutputBusy, OutputRefused, lock_output

T0 = 100.0
RATE = 15.0
SQUEEZE = 3
ORIGIN = T0 + SQUEEZE / RATE            # the first regulate step's deadline
ATTRS = {"agent": "pi", "sim": True, "p_rest": 1.0, "p_init": 2.0, "setpoint": 3.0, "bottle": 0, "config": "{}"}

#: what a per-step dataset is, spelled out here (the check below does not use squeezelab's lists)
PER_STEP = ("time", "phase", "observations/qpos", "observations/images/wrist", "observations/pressure",
            "observations/trigger", "observations/age", "action", "agent/action", "command/width",
            "timing/tick", "timing/scheduled", "timing/actual", "timing/compute")
STREAMS = (("scale/time", "scale/weight", "scale/stable"), ("bottle/time", "bottle/pressure"))


def rec(k: int, image_shape) -> StepRecord:
    t = T0 + k / RATE
    img = np.full(tuple(image_shape) + (3,), k % 256, np.uint8) if image_shape else None
    return StepRecord(
        t=t, phase=E.PHASE_REGULATE if k >= SQUEEZE else E.PHASE_SQUEEZE,
        qpos=np.arange(13, dtype=np.float32) + k, image=img, pressure=101_000.0 + k,
        ages=(0.01, 0.02, 0.03, 0.04), action=-0.01 * k, agent_action=-0.02 * k, command_width=60.0 - 0.01 * k,
        tick=k, scheduled=t, actual=t + 1e-4, compute=1e-3)


def fill(w: EpisodeWriter, n: int, image_shape) -> None:
    for k in range(n):
        w.append(rec(k, image_shape))
        if k % 4 == 0:
            w.add_scale([T0 + k / RATE], [0.1 * k], [True])
        w.add_pressure([T0 + k / RATE], [101_000.0 + k])


def drain(w: EpisodeWriter, timeout: float = 30.0) -> None:
    """Hand the open chunk over and wait until the writer thread has written every chunk."""
    w._hand_over()
    t0 = time.monotonic()
    while w._written_chunks < w._queued_chunks:
        assert time.monotonic() - t0 < timeout and not w.failed, "the writer did not catch up"
        time.sleep(0.005)


def make_partial(folder: Path, index: int = 0, n: int = 40, image_shape=(6, 8), **kw) -> Path:
    """The ``.partial`` a writer killed after its last flush leaves behind."""
    work = folder.parent / f"_writer_{folder.name}_{index}"
    w = EpisodeWriter(work / E.episode_name(index), {**ATTRS, "trial": index}, image_shape, flush_every=8, **kw)
    fill(w, n, image_shape)
    drain(w)
    folder.mkdir(parents=True, exist_ok=True)
    dst = E.partial_path(folder / E.episode_name(index))
    shutil.copyfile(w.tmp, dst)
    w.abort()
    w.wait()
    shutil.rmtree(work, ignore_errors=True)
    return dst


def write_trial(path: Path, n: int = 40, image_shape=(6, 8), t_origin: float = ORIGIN, **kw) -> Path:
    w = EpisodeWriter(path, {**ATTRS, "trial": 0}, image_shape, flush_every=8, **kw)
    fill(w, n, image_shape)
    w.finish("scale", True, t_origin=t_origin)
    return w.wait()


def verify(path: Path) -> dict:
    """A finished trial file, checked with h5py alone; returns its content for comparisons."""
    with h5py.File(path, "r") as f:
        lengths = {name: f[name].shape[0] for name in PER_STEP if name in f}
        assert len(set(lengths.values())) == 1, lengths
        t = f["time"][...]
        assert t.dtype.kind == "f" and np.isfinite(t).all() and (np.diff(t) >= 0).all()
        assert bool(f.attrs["time_shifted"]) and bool(f.attrs["finalised"]) and "shift_pending" not in f.attrs
        reg = np.flatnonzero(f["phase"][...] == 1) if "phase" in f else []
        if len(reg):                        # regulation starts at 0: shifted once
            assert abs(t[reg[0]]) < 1e-9, t[reg[0]]
        for cols in STREAMS:
            ls = {c: f[c].shape[0] for c in cols if c in f}
            assert len(set(ls.values())) <= 1, ls
            st = f[cols[0]][...]
            if len(st) and len(t):
                assert st.min() >= t[0] - 3.0 and st.max() <= t[-1] + 3.0     # as benchmarks/crashpoints.py
        content = {"attrs": {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}}
        f.visititems(lambda name, obj: content.__setitem__(name, obj[...]) if isinstance(obj, h5py.Dataset) else None)
    return content


def same(a: dict, b: dict, skip: tuple[str, ...] = ()) -> None:
    assert set(a) == set(b)
    for k in a:
        if k == "attrs":
            ka = {x: v for x, v in a[k].items() if x not in skip}
            kb = {x: v for x, v in b[k].items() if x not in skip}
            assert ka == kb
        else:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".episode_"))


def listed(folder: Path) -> list[str]:
    return sorted(t["file"] for t in json.loads((folder / "manifest.json").read_text())["trials"])


# ---------------------------------------------------------------------------
# The writer: shifted once, finalised last, never edits the .partial in place
# ---------------------------------------------------------------------------


def test_a_finished_file_is_shifted_once_and_finalised(tmp_path: Path) -> None:
    path = write_trial(tmp_path / "episode_0000.hdf5")
    c = verify(path)
    assert c["attrs"]["t_origin"] == pytest.approx(ORIGIN) and c["attrs"]["complete"]
    assert c["time"][SQUEEZE] == 0.0 and c["time"][0] == pytest.approx(-SQUEEZE / RATE)
    assert c["timing/scheduled"][SQUEEZE] == 0.0 and c["scale/time"][0] == pytest.approx(-SQUEEZE / RATE)
    assert c["bottle/time"][-1] == pytest.approx(c["time"][-1])
    assert leftovers(tmp_path) == []
    assert E.RECOVERY_CUT not in c["attrs"]


def test_an_unset_t_origin_is_inferred_not_nan(tmp_path: Path) -> None:
    """A trial that ends before its protocol set t_origin (NaN) still gets finite times."""
    c = verify(write_trial(tmp_path / "episode_0000.hdf5", t_origin=float("nan")))
    assert c["attrs"]["t_origin"] == pytest.approx(ORIGIN)


def test_a_manual_trial_layout_passes_the_check(tmp_path: Path) -> None:
    """No gripper, no camera: the manual protocol's layout (protocols/manual.py)."""
    path = tmp_path / "episode_0000.hdf5"
    w = EpisodeWriter(path, {**ATTRS, "agent": "manual"}, None, with_gripper=False, with_trigger=False)
    for k in range(30):
        t = T0 + k * 0.05
        w.append(StepRecord(t=t, phase=E.PHASE_REGULATE, qpos=None, image=None, pressure=101_000.0 + k,
                            ages=(np.nan,) * 4, action=None, agent_action=None, command_width=None, tick=k,
                            scheduled=t, actual=t, compute=0.0))
        w.add_pressure([t], [101_000.0 + k])
    w.finish("timeout", True, t_origin=T0)
    w.wait()
    verify(path)
    ep = read_episode(path)
    assert ep.qpos is None and len(ep.time) == 30 and ep.time[0] == 0.0


# ---------------------------------------------------------------------------
# Recovery, from each crashed state
# ---------------------------------------------------------------------------


def clean_recovery(tmp_path: Path, **partial) -> dict:
    ref = tmp_path / "reference"
    make_partial(ref, **partial)
    with Dataset.open(ref):
        pass
    return verify(ref / "episode_0000.hdf5")


def test_a_killed_trial_is_recovered_shifted_once(tmp_path: Path) -> None:
    d = tmp_path / "d"
    partial = make_partial(d)
    raw = h5py.File(partial, "r")
    raw_time = raw["time"][...]
    raw.close()
    with Dataset.open(d) as ds:
        assert [r.outcome for r in ds.recovered] == ["recovered"]
    c = verify(d / "episode_0000.hdf5")
    a = c["attrs"]
    assert not a["complete"] and a["stop_reason"] == "interrupted" and a["recovered"]
    assert a["t_origin"] == pytest.approx(ORIGIN)
    np.testing.assert_allclose(c["time"], raw_time - ORIGIN)
    assert a["duration_s"] == pytest.approx(c["time"][-1])
    assert leftovers(d) == [] and listed(d) == ["episode_0000.hdf5"]
    # A second start changes nothing: the shift is never repeated.
    before = (d / "episode_0000.hdf5").read_bytes()
    with Dataset.open(d) as ds:
        assert ds.recovered == [] and ds.next_index == 1
    assert (d / "episode_0000.hdf5").read_bytes() == before


def test_a_partial_killed_while_images_were_written_is_cut_to_the_common_length(tmp_path: Path) -> None:
    """237 steps but 150 images (and streams beyond them): every per-step dataset is cut to 150."""
    d = tmp_path / "d"
    partial = make_partial(d, n=237)
    with h5py.File(partial, "r+") as f:       # the state of a kill inside the images' write
        f["observations/images/wrist"].resize((150, 6, 8, 3))
        f["scale/weight"].resize((f["scale/weight"].shape[0] - 2,))
    with Dataset.open(d) as ds:
        line = ds.recovered[0].line()
    assert "cut to the steps every dataset holds" in line and "/time 237 -> 150" in line
    c = verify(d / "episode_0000.hdf5")
    assert c["time"].shape == (150,) and c["observations/images/wrist"].shape == (150, 6, 8, 3)
    assert c["observations/images/wrist"][149].max() == 149
    cut = json.loads(c["attrs"][E.RECOVERY_CUT])
    assert cut["time"] == [237, 150] and cut["observations/qpos"] == [237, 150]
    assert "observations/images/wrist" not in cut
    # the scale stream: one length, and only the readings inside the kept steps' span (+ margin)
    assert cut["scale/time"][1] == cut["scale/weight"][1] == len(c["scale/time"]) < 60
    assert c["scale/time"].max() <= c["time"][-1] + E.RECOVERY_STREAM_MARGIN_S
    ep = read_episode(d / "episode_0000.hdf5", images=True)
    assert len(ep.time) == 150 and ep.images.shape[0] == 150


def test_killed_while_the_finished_file_was_written_recovers_from_the_partial(tmp_path: Path) -> None:
    """A .finishing without `finalised` (killed while it was written) is discarded, never trusted."""
    ref = clean_recovery(tmp_path)
    for size in (0, 100, 3000, None):
        d = tmp_path / f"d{size}"
        partial = make_partial(d)
        fin = E.finishing_path(d / "episode_0000.hdf5")
        E.finish_trial_file(partial, fin, t_origin=ORIGIN, attrs={"stop_reason": "scale", "complete": True})
        if size is None:                      # whole, but killed before its `finalised` flag
            with h5py.File(fin, "r+") as f:
                del f.attrs["finalised"]
        else:
            data = fin.read_bytes()
            fin.write_bytes(data[:size])
        with Dataset.open(d) as ds:
            assert [r.outcome for r in ds.recovered] == ["recovered"]
        same(verify(d / "episode_0000.hdf5"), ref)
        assert leftovers(d) == []


def test_killed_just_before_the_link_the_finished_trial_is_published_as_finished(tmp_path: Path) -> None:
    d = tmp_path / "d"
    partial = make_partial(d)
    fin = E.finishing_path(d / "episode_0000.hdf5")
    E.finish_trial_file(partial, fin, t_origin=ORIGIN, attrs={"stop_reason": "scale", "complete": True})
    with Dataset.open(d) as ds:
        assert [r.outcome for r in ds.recovered] == ["published"]
        assert "published as episode_0000.hdf5" in ds.recovered[0].line()
    c = verify(d / "episode_0000.hdf5")
    assert c["attrs"]["complete"] and c["attrs"]["stop_reason"] == "scale" and "recovered" not in c["attrs"]
    assert leftovers(d) == [] and listed(d) == ["episode_0000.hdf5"]


@pytest.mark.parametrize("left", ["partial+finishing", "finishing", "partial"])
def test_killed_between_the_link_and_the_unlinks_only_the_names_are_removed(tmp_path: Path, left: str) -> None:
    """The leftover names are the final file itself: removed, nothing in lost+found."""
    d = tmp_path / "d"
    partial = make_partial(d)
    final = d / "episode_0000.hdf5"
    fin = E.finishing_path(final)
    E.finish_trial_file(partial, fin, t_origin=ORIGIN, attrs={"stop_reason": "scale", "complete": True})
    if left == "partial":           # an older writer linked the .partial itself
        fin.unlink()
        os.link(partial, final)
    else:
        os.link(fin, final)
        if left == "finishing":
            partial.unlink()
    with Dataset.open(d) as ds:
        assert [r.outcome for r in ds.recovered] == ["cleaned", "listed"]
        assert "removed" in ds.recovered[0].line()
    assert leftovers(d) == [] and not (d / "lost+found").exists()
    assert listed(d) == ["episode_0000.hdf5"]
    if left != "partial":
        assert verify(final)["attrs"]["complete"]


def test_a_partial_beside_a_different_final_file_still_goes_to_lost_and_found(tmp_path: Path) -> None:
    d = tmp_path / "d"
    make_partial(d)
    shutil.copyfile(write_trial(tmp_path / "other" / "episode_0000.hdf5"), d / "episode_0000.hdf5")
    with Dataset.open(d) as ds:
        assert ds.recovered[0].outcome == "moved" and "already exists" in ds.recovered[0].line()
    assert (d / "lost+found" / "episode_0000.hdf5.partial").exists()


class Stop(Exception):
    """Where a test stops the in-place shift (the state a SIGKILL there leaves)."""


@pytest.mark.parametrize("stop", ["scratch", "pending", "move1", "move3", "moved", "shifted"])
def test_a_writer_killed_in_its_time_shift_is_recovered_shifted_once(tmp_path: Path, monkeypatch,
                                                                      stop: str) -> None:
    """The writer shifts in place, restartably; recovery takes each column where it stands."""
    ref = clean_recovery(tmp_path)
    d = tmp_path / "d"
    partial = make_partial(d)
    moves = [0]
    original_move = h5py.Group.move
    original_flush = h5py.File.flush

    def move(self, a, b):
        if stop in ("move1", "move3") and moves[0] == int(stop[4:]):
            raise Stop
        moves[0] += 1
        return original_move(self, a, b)

    def flush(self):
        original_flush(self)
        if stop == "scratch" and "_shift" in self and "shift_pending" not in self.attrs:
            raise Stop                                  # (a) written, not yet recorded
        if stop == "pending" and "shift_pending" in self.attrs and moves[0] == 0:
            raise Stop
        if stop == "moved" and "shift_pending" in self.attrs and "_shift" in self and not len(self["_shift"]):
            raise Stop                                  # (b) done, (c) not
        if stop == "shifted" and "time_shifted" in self.attrs:
            raise Stop                                  # (c) done, not finalised

    monkeypatch.setattr(h5py.Group, "move", move)
    monkeypatch.setattr(h5py.File, "flush", flush)
    with pytest.raises(Stop):
        E.finish_in_place(partial, t_origin=ORIGIN, attrs={"stop_reason": "scale", "complete": True})
    monkeypatch.undo()
    pending = stop not in ("scratch", "shifted")
    with h5py.File(partial, "r") as f:
        assert ("shift_pending" in f.attrs) == pending
        if pending:
            with pytest.raises(EpisodeError, match="shift_pending"):
                check_trial_file(f, partial)            # never readable half shifted
    with Dataset.open(d) as ds:
        assert [r.outcome for r in ds.recovered] == ["recovered"]
    c = verify(d / "episode_0000.hdf5")
    same(c, ref)
    assert leftovers(d) == []


def test_a_partial_the_writer_finalised_in_place_is_published_as_finished(tmp_path: Path) -> None:
    """Killed after `finalised`, before the link: the trial stays complete, not interrupted."""
    d = tmp_path / "d"
    partial = make_partial(d)
    E.finish_in_place(partial, t_origin=ORIGIN, attrs={"stop_reason": "scale", "complete": True})
    with Dataset.open(d) as ds:
        assert [r.outcome for r in ds.recovered] == ["published"]
    c = verify(d / "episode_0000.hdf5")
    assert c["attrs"]["complete"] and c["attrs"]["stop_reason"] == "scale" and "recovered" not in c["attrs"]
    assert leftovers(d) == [] and listed(d) == ["episode_0000.hdf5"]


def test_recovery_on_a_full_disk_finishes_in_place(tmp_path: Path, monkeypatch) -> None:
    """No room for a second copy: the .partial is finished in place (restartable) instead."""
    import errno

    ref = clean_recovery(tmp_path)
    d = tmp_path / "d"
    make_partial(d)

    def full(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(E, "finish_trial_file", full)
    with Dataset.open(d) as ds:
        assert [r.outcome for r in ds.recovered] == ["recovered"]
    same(verify(d / "episode_0000.hdf5"), ref)
    assert leftovers(d) == []


# ---------------------------------------------------------------------------
# SIGKILL at the n-th write-family call, in a subprocess
# ---------------------------------------------------------------------------

KILLER = r"""
import os, signal, sys, time
from pathlib import Path
import h5py

mode, folder, k = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
armed, calls = [False], [0]

def killer(fn):
    def wrapped(*a, **kw):
        if armed[0]:
            calls[0] += 1
            if calls[0] == k:
                os.kill(os.getpid(), signal.SIGKILL)
        return fn(*a, **kw)
    return wrapped

for name in ("link", "unlink", "fsync", "replace", "rename"):
    setattr(os, name, killer(getattr(os, name)))
h5py.File.flush = killer(h5py.File.flush)
h5py.File.close = killer(h5py.File.close)

sys.path.insert(0, os.path.dirname(sys.argv[4]))
from test_recovery import ORIGIN, drain, fill, ATTRS
from squeezelab.dataset import Dataset
from squeezelab.episodes import EpisodeWriter, episode_name

if mode == "recover":
    armed[0] = True
    Dataset.open(folder).close()
else:
    w = EpisodeWriter(folder / episode_name(0), {**ATTRS, "trial": 0}, (6, 8), flush_every=8)
    fill(w, 40, (6, 8))
    drain(w)
    armed[0] = True
    w.finish("scale", True, t_origin=ORIGIN)
    w.wait()
print("calls", calls[0], flush=True)
"""


def run_killed(tmp_path: Path, mode: str, folder: Path, k: int) -> str | None:
    """Run ``mode`` killed at its k-th call; the number of calls when it was not killed."""
    script = tmp_path / "killer.py"
    if not script.exists():
        script.write_text(KILLER)
    r = subprocess.run([sys.executable, str(script), mode, str(folder), str(k), __file__],
                       capture_output=True, text=True, timeout=120)
    if r.returncode == -9:
        return None
    assert r.returncode == 0, r.stderr
    return r.stdout.split()[-1]


@pytest.mark.slow
@pytest.mark.timeout(60)          # 5 s: some 40 subprocesses
def test_sigkill_anywhere_in_the_recovery_gives_the_clean_recovery(tmp_path: Path) -> None:
    crashed = tmp_path / "crashed"
    make_partial(crashed, n=60)
    with h5py.File(E.partial_path(crashed / "episode_0000.hdf5"), "r+") as f:
        f["observations/images/wrist"].resize((45, 6, 8, 3))         # and a cut to make
    ref_dir = tmp_path / "ref"
    shutil.copytree(crashed, ref_dir)
    with Dataset.open(ref_dir):
        pass
    ref = verify(ref_dir / "episode_0000.hdf5")
    killed_at = 0
    for k in range(1, 40):
        d = tmp_path / f"k{k}"
        shutil.copytree(crashed, d)
        done = run_killed(tmp_path, "recover", d, k)
        if done is not None:
            break
        killed_at += 1
        with Dataset.open(d):               # the next start
            pass
        same(verify(d / "episode_0000.hdf5"), ref)
        assert leftovers(d) == [] and listed(d) == ["episode_0000.hdf5"], k
        assert not (d / "lost+found").exists()
    assert killed_at >= 5                     # it did stop at every call of the sequence


@pytest.mark.slow
@pytest.mark.timeout(60)          # 7 s: some 40 subprocesses
def test_sigkill_anywhere_in_the_writers_finish_loses_nothing(tmp_path: Path) -> None:
    ref = verify(write_trial(tmp_path / "ref" / "episode_0000.hdf5"))
    outcomes = set()
    for k in range(1, 40):
        d = tmp_path / f"k{k}"
        d.mkdir()
        done = run_killed(tmp_path, "write", d, k)
        if done is not None:
            outcomes.add("finished")
            break
        with Dataset.open(d):
            pass
        c = verify(d / "episode_0000.hdf5")
        if c["attrs"].get("recovered"):
            outcomes.add("recovered")
            np.testing.assert_array_equal(c["time"], ref["time"])     # the same shift, once
            np.testing.assert_array_equal(c["observations/images/wrist"], ref["observations/images/wrist"])
        else:                   # finished by the writer before it died: published as it finished
            outcomes.add("published")
            same(c, ref, skip=("started_at",))
        assert leftovers(d) == [] and listed(d) == ["episode_0000.hdf5"], k
    assert outcomes == {"recovered", "published", "finished"}


def test_a_writer_killed_mid_trial_in_a_subprocess_is_recovered(tmp_path: Path) -> None:
    d = tmp_path / "d"
    d.mkdir()
    code = (f"import sys, time; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            "from test_recovery import *; "
            f"w = EpisodeWriter(Path({str(d)!r}) / 'episode_0000.hdf5', {{**ATTRS, 'trial': 0}}, (6, 8), "
            "flush_every=8); fill(w, 50, (6, 8)); drain(w); print('ready', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        p.kill()
        p.wait(10)
    finally:
        p.kill()
    with Dataset.open(d) as ds:
        assert [r.outcome for r in ds.recovered] == ["recovered"]
    c = verify(d / "episode_0000.hdf5")
    assert c["time"].shape == (50,) and not c["attrs"]["complete"]


# ---------------------------------------------------------------------------
# The reader refuses an inconsistent file by name
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind, msg", [
    ("strings", "/time is not numeric"),
    ("nan", "/time holds 1 non-finite"),
    ("backwards", "/time goes backwards"),
    ("half-shifted", "shift_pending"),
    ("stream-off", "/scale/time spans"),
    ("images", "/observations/images/wrist has 30 rows for 40 steps"),
    ("no-pressure", "missing /observations/pressure"),
    ("stream-lengths", "stream columns"),
])
def test_an_inconsistent_file_is_refused_by_name(tmp_path: Path, kind: str, msg: str) -> None:
    path = write_trial(tmp_path / "episode_0000.hdf5")
    with h5py.File(path, "r+") as f:
        if kind == "strings":
            t = f["time"][...]
            del f["time"]
            f["time"] = np.array([f"{x:.3f}" for x in t], dtype="S16")
        elif kind == "nan":
            f["time"][5] = np.nan
        elif kind == "backwards":
            f["time"][5] = f["time"][4] - 1.0
        elif kind == "half-shifted":
            f.attrs["shift_pending"] = ORIGIN
        elif kind == "stream-off":
            f["scale/time"][...] = f["scale/time"][...] + 13.0 + E.STREAM_MARGIN_S
        elif kind == "images":
            f["observations/images/wrist"].resize((30, 6, 8, 3))
        elif kind == "no-pressure":
            del f["observations/pressure"]
        else:
            f["bottle/pressure"].resize((3,))
    with pytest.raises(EpisodeError, match=msg) as e:
        read_episode(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)
    with h5py.File(path, "r") as f, pytest.raises(EpisodeError, match=msg):
        check_trial_file(f, path)


def test_the_check_reads_no_image(tmp_path: Path) -> None:
    """Images whose compressed chunks are garbage: the check passes (it reads shapes only),
    a reader that asks for the images gets one line naming the file."""
    path = write_trial(tmp_path / "episode_0000.hdf5", n=40, image_shape=(64, 64))
    with h5py.File(path, "r") as f:
        ds = f["observations/images/wrist"]
        chunks = [ds.id.get_chunk_info(i) for i in range(ds.id.get_num_chunks())]
    with open(path, "r+b") as fh:
        for c in chunks:
            fh.seek(c.byte_offset)
            fh.write(b"\xff" * c.size)
    with h5py.File(path, "r") as f:
        check_trial_file(f, path)
        with pytest.raises(OSError):
            f["observations/images/wrist"][0]
    assert len(read_episode(path).time) == 40
    with pytest.raises(EpisodeError, match="unreadable /observations/images/wrist") as e:
        read_episode(path, images=True)
    assert str(path) in str(e.value)


# ---------------------------------------------------------------------------
# The manifest
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("damage", ["{broken", '{"runs": [], "trials": 5}', "[1, 2]", '{"trials": [3]}'])
def test_a_damaged_manifest_is_rebuilt_from_the_trial_files(tmp_path: Path, damage: str, caplog) -> None:
    d = tmp_path / "d"
    for i in range(2):
        write_trial(d / E.episode_name(i))
    (d / "manifest.json").write_text(damage)
    with pytest.raises(EpisodeError, match=r"manifest.json: unreadable manifest .*rebuilds it"):
        E.read_manifest(d)                    # a reader outside a writer: one clear line
    data, bad = E.rebuild_manifest(d)         # or in memory, nothing written
    assert [t["file"] for t in data["trials"]] == ["episode_0000.hdf5", "episode_0001.hdf5"] and bad == []
    assert (d / "manifest.json").read_text() == damage
    with caplog.at_level(logging.INFO), Dataset.open(d) as ds:
        lines = [r.line() for r in ds.recovered]
        assert ds.next_index == 2
    assert len(lines) == 1 and "manifest.json: damaged" in lines[0] and "rebuilt from the trial files" in lines[0]
    assert "manifest.json.damaged-1" in lines[0]
    assert (d / "manifest.json.damaged-1").read_text() == damage
    assert listed(d) == ["episode_0000.hdf5", "episode_0001.hdf5"]
    # reported once: Dataset.open leaves the printing to its caller (logged at INFO only)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING and r.name == "squeezelab.dataset"]
    assert any("rebuilt" in r.getMessage() for r in caplog.records if r.levelno == logging.INFO)


def test_recovery_lines_are_not_logged_as_warnings(tmp_path: Path, caplog) -> None:
    d = tmp_path / "d"
    make_partial(d)
    with caplog.at_level(logging.INFO), Dataset.open(d) as ds:
        assert len(ds.recovered) == 1
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


# ---------------------------------------------------------------------------
# Locks and the --out
# ---------------------------------------------------------------------------


def test_a_dataset_writer_and_an_output_publisher_exclude_each_other(tmp_path: Path) -> None:
    d = tmp_path / "d"
    with Dataset.open(d):
        assert (tmp_path / ".d.lock").exists() and (d / ".lock").exists()
        with pytest.raises(OutputBusy, match=f"pid {os.getpid()}"):
            lock_output(d)                    # an export/merge publishing into d
    with lock_output(d):
        with pytest.raises(DatasetBusy, match=f"pid {os.getpid()}") as e:
            Dataset.open(d)
        assert isinstance(e.value, OutputBusy)
    Dataset.open(d).close()                   # both released


def test_a_caller_holding_the_output_lock_hands_it_over(tmp_path: Path) -> None:
    d = tmp_path / "d"
    with lock_output(d) as held:
        with Dataset.open(d, output_lock=held):
            with pytest.raises(DatasetBusy):
                Dataset.open(d)
        assert held.held                      # still the caller's
        with pytest.raises(OutputBusy):
            lock_output(d)


def test_out_naming_a_regular_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputRefused, match="is a file"):
        Dataset.open(f)
    with pytest.raises(OutputRefused, match="is a file"):
        Dataset.open(f / "sub")
    assert f.read_text() == "x"


def test_cli_out_naming_a_file_exits_2(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    r = subprocess.run([sys.executable, "-m", "squeezelab", "collect", "--quiet", "--trials", "1", "--out", str(f),
                        "--set", "rig.camera.driver=none"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "is a file" in r.stderr + r.stdout and "Traceback" not in r.stderr


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("unshare"), reason="needs root and unshare for a mount")
def test_a_read_only_parent_falls_back_to_the_folder_lock(tmp_path: Path) -> None:
    """The parent folder is read-only, the dataset folder (another mount) writable."""
    p = tmp_path / "ro"
    p.mkdir()
    code = (f"from squeezelab.dataset import Dataset; d = Dataset.open({str(p / 'd')!r}); "
            "print('open', d._outer is None, flush=True); d.close()")
    sh = (f"mount -t tmpfs -o size=2M tmpfs {p} && mkdir {p}/d && mount -t tmpfs -o size=2M tmpfs {p}/d && "
          f"mount -o remount,ro {p} && {sys.executable} -c \"{code}\" && ls -a {p}/d")
    r = subprocess.run(["unshare", "-m", "sh", "-c", sh], capture_output=True, text=True, timeout=120)
    if "unshare failed" in r.stderr or "Operation not permitted" in r.stderr:
        pytest.skip(f"no mount namespace here: {r.stderr.strip()}")
    assert r.returncode == 0, r.stderr
    assert "open True" in r.stdout and ".lock" in r.stdout.split()


# ---------------------------------------------------------------------------
# A bounded writer queue
# ---------------------------------------------------------------------------


def test_a_writer_that_cannot_keep_up_fails_in_one_line_and_keeps_what_was_queued(tmp_path: Path,
                                                                                 monkeypatch) -> None:
    gate = threading.Event()
    original = EpisodeWriter._write_chunk

    def slow(self, c):
        gate.wait(30)
        original(self, c)

    monkeypatch.setattr(EpisodeWriter, "_write_chunk", slow)
    path = tmp_path / "episode_0000.hdf5"
    w = EpisodeWriter(path, {**ATTRS, "trial": 0}, (6, 8), flush_every=8, max_backlog_bytes=0)
    limit = w.max_backlog_bytes
    assert limit == 4 * w._chunk_bytes                  # at least four chunks' worth
    for k in range(400):
        w.append(rec(k, (6, 8)))
    assert w.failed and w.failure.startswith("the writer cannot keep up: ") and w.failure.endswith("chunks behind")
    assert "\n" not in w.failure
    assert (w._queued_bytes - w._written_bytes) <= limit   # bounded: nothing queued past it
    assert w.dropped > 0
    gate.set()
    w.finish("fault", False, t_origin=ORIGIN, fault=w.failure)
    w.wait()                                  # the file is kept, ending at the last chunk queued
    c = verify(path)
    assert c["attrs"]["fault"].startswith("the writer cannot keep up")
    assert 0 < c["time"].shape[0] <= 5 * 8


def test_the_loop_ends_the_trial_as_a_fault_when_the_writer_falls_behind(tmp_path: Path, monkeypatch) -> None:
    import asyncio

    from squeezelab.agents.registry import make_agent
    from squeezelab.config import load_config
    from squeezelab.session import run_collection

    original = EpisodeWriter._write_chunk

    def slow(self, c):
        time.sleep(0.3)
        original(self, c)

    monkeypatch.setattr(EpisodeWriter, "_write_chunk", slow)
    monkeypatch.setattr(EpisodeWriter, "MAX_BACKLOG_BYTES", 0)
    cfg = load_config(None, overrides={"rig.camera": {"driver": "none"}, "episodes.flush_every": 2})
    res = asyncio.run(run_collection(cfg, make_agent("pi", cfg), tmp_path, trials=1, bottles=None, live=False))
    r = res.status.results[0]
    assert r.stop_reason == "fault" and r.detail.startswith("the writer cannot keep up: "), r.detail
    c = verify(tmp_path / "episode_0000.hdf5")
    assert c["attrs"]["fault"] == r.detail
