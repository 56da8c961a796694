"""`export`, `merge`, `view --save` and `--view rrd:` under the output discipline (issue 24).

Every one of them locks its output for the run, writes it beside its final name and
publishes it whole; replaces an existing one only with ``--overwrite`` and never an input;
refuses a trial whose content is already in a merge; leaves an inconsistent trial file out
by name; refuses non-finite state or action; and on a full disk or a read-only folder says
so in one line, exits non-zero and leaves nothing under the final name and no temporary.
The disk cases run the real CLI in a subprocess on a tiny tmpfs in its own mount namespace
(``unshare -m``, as benchmarks/faults.py does): they need root.
"""

from __future__ import annotations

import os
import shlex
import stat
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from squeezelab.cli import main
from squeezelab.episodes import list_episodes, read_manifest
from squeezelab.export import ExportError, find_trials
from squeezelab.export.merge import content_digest, merge
from squeezelab.export.samples import write_dataset, write_trial
from squeezelab.outputs import lock_output

SQUEEZELAB = Path(sys.executable).parent / "squeezelab"


def _sha_all(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) <= 3, err          # one message (rich may wrap a long one)
    return " ".join(err.split())


def _hidden_leftovers(parent: Path) -> list[str]:
    """What is beside the outputs besides lock files: a temporary would show here."""
    return sorted(p.name for p in parent.iterdir() if p.name.startswith(".") and not p.name.endswith(".lock"))


@pytest.fixture
def src(tmp_path):
    d = tmp_path / "src"
    write_dataset(d, 3)
    return d


# --------------------------------------------------------------------------- 1. the output discipline

@pytest.mark.parametrize("fmt", ["act", "lerobot"])
def test_export_never_replaces_an_input(src, tmp_path, capsys, fmt):
    """`export D --format act --out D --overwrite` used to replace D's raw trials by the export."""
    before = _sha_all(src)
    assert main(["export", str(src), "--format", fmt, "--out", str(src), "--overwrite"]) == 2
    assert "is one of the inputs" in _err_line(capsys)
    assert main(["export", str(src), "--format", fmt, "--out", str(src / "inner"), "--overwrite"]) == 2
    assert "inside the input" in _err_line(capsys)
    assert main(["export", str(src / "episode_0001.hdf5"), "--format", fmt, "--out", str(src), "--overwrite"]) == 2
    assert "contains the input" in _err_line(capsys)
    assert _sha_all(src) == before and not (src / "inner").exists()


def test_merge_overwrite_replaces_only_when_asked_and_never_an_input(src, tmp_path, capsys):
    out = tmp_path / "m"
    assert main(["merge", str(src), "--out", str(out)]) == 0
    capsys.readouterr()
    other = tmp_path / "other"
    write_dataset(other, 1, seed=9)
    assert main(["merge", str(other), "--out", str(out)]) == 2
    assert "exists" in _err_line(capsys) and len(list_episodes(out)) == 3
    assert main(["merge", str(other), "--out", str(out), "--overwrite"]) == 0
    assert len(list_episodes(out)) == 1
    before = _sha_all(src)
    assert main(["merge", str(src), "--out", str(src), "--overwrite"]) == 2
    assert "one of the inputs" in _err_line(capsys)
    assert _sha_all(src) == before
    assert _hidden_leftovers(tmp_path) == []


def test_a_folder_a_collect_holds_is_never_replaced(src, tmp_path, capsys):
    """`--overwrite` of a dataset folder whose own DIR/.lock is held (a collect writing into it): busy, exit 2."""
    target = tmp_path / "live"
    write_dataset(target, 2, seed=4)
    before = _sha_all(target)
    held = lock_output(target, "squeezelab collect (test)", lock_path=target / ".lock")
    try:
        for argv in (["export", str(src), "--format", "act", "--out", str(target), "--overwrite"],
                     ["merge", str(src), "--out", str(target), "--overwrite"]):
            assert main(argv) == 2
            assert "being written" in _err_line(capsys)
    finally:
        held.release()
    after = _sha_all(target)
    after.pop(".lock", None)
    before.pop(".lock", None)
    assert after == before
    assert _hidden_leftovers(tmp_path) == []


def test_two_exports_into_one_folder_the_second_is_busy(src, tmp_path, capsys):
    out = tmp_path / "out"
    first = lock_output(out, "squeezelab export (the first)")      # what a running export holds
    try:
        assert main(["export", str(src), "--format", "act", "--out", str(out)]) == 2
        line = _err_line(capsys)
        assert "being written" in line and "the first" in line
        assert main(["merge", str(src), "--out", str(out)]) == 2
    finally:
        first.release()
    assert not out.exists()
    assert main(["export", str(src), "--format", "act", "--out", str(out)]) == 0


@pytest.mark.parametrize("argv", [["export", "{src}", "--format", "act", "--out", "{out}"],
                                  ["export", "{src}", "--format", "lerobot", "--out", "{out}"],
                                  ["merge", "{src}", "--out", "{out}"]])
def test_an_out_that_is_a_file_is_refused_with_exit_2(src, tmp_path, capsys, argv):
    """It used to exit 1; a bad --out is bad input (exit 2), even with --overwrite."""
    out = tmp_path / "a_file"
    out.write_text("mine")
    args = [a.format(src=src, out=out) for a in argv]
    for extra in ([], ["--overwrite"]):
        assert main(args + extra) == 2
        assert "is a file" in _err_line(capsys)
    assert out.read_text() == "mine"


def test_output_folders_take_the_umask(src, tmp_path):
    old = os.umask(0o027)
    try:
        assert main(["export", str(src), "--format", "act", "--out", str(tmp_path / "a")]) == 0
        assert main(["merge", str(src), "--out", str(tmp_path / "m")]) == 0
    finally:
        os.umask(old)
    for name in ("a", "m"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o750, name


# --------------------------------------------------------------------------- 2. view --save and --view rrd:

rr = pytest.importorskip("rerun")


def test_view_save_refuses_an_existing_file_unless_overwrite(src, tmp_path, capsys):
    trial = src / "episode_0000.hdf5"
    keep = tmp_path / "keep.rrd"
    keep.write_bytes(b"not mine to replace")
    assert main(["view", str(trial), "--save", str(keep)]) == 2
    assert "exists" in _err_line(capsys) and keep.read_bytes() == b"not mine to replace"
    assert main(["view", str(trial), "--save", str(keep), "--overwrite"]) == 0
    assert keep.read_bytes()[:4] == b"RRF2"
    before = trial.read_bytes()
    assert main(["view", str(trial), "--save", str(trial), "--overwrite"]) == 2
    assert "one of the inputs" in _err_line(capsys) and trial.read_bytes() == before
    assert _hidden_leftovers(tmp_path) == [] and _hidden_leftovers(src) == []


def test_collect_view_rrd_refuses_an_existing_file(tmp_path, capsys):
    """`--view rrd:PATH` used to overwrite a trial file ("not an HDF5 file" afterwards), exit 0."""
    victim = tmp_path / "old" / "episode_0000.hdf5"
    write_trial(victim.parent, 0)
    before = victim.read_bytes()
    out = tmp_path / "new"
    assert main(["collect", "--agent", "pi", "--trials", "1", "--out", str(out), "--quiet",
                 "--view", f"rrd:{victim}"]) == 2
    assert "exists" in _err_line(capsys)
    assert victim.read_bytes() == before and not out.exists()


def test_an_rrd_without_its_footer_is_never_published(tmp_path):
    from squeezelab.liveview import RrdOutput
    from squeezelab.outputs import OutputWriteError

    path = tmp_path / "cut.rrd"
    o = RrdOutput(path)
    o.tmp.write_bytes(b"RRF2" + b"\0" * 100)          # a file cut short: no footer
    with pytest.raises(OutputWriteError, match="cut.rrd"):
        o.finish(None)
    assert not path.exists() and _hidden_leftovers(tmp_path) == []


def test_a_flush_that_never_returns_is_abandoned_not_waited_for(monkeypatch):
    """rerun-sdk's flush sometimes hangs once its file writer died on a full disk."""
    import threading

    from squeezelab import liveview

    gate = threading.Event()

    class Stuck:
        def flush(self, timeout_sec):
            gate.wait()

        def disconnect(self):
            pass

    monkeypatch.setattr(liveview, "FINISH_GRACE_S", 0.2)
    monkeypatch.setattr(liveview, "_ABANDONED", [])
    try:
        problem = liveview.finish_stream(Stuck(), "rrd:x.rrd", timeout=0.1)
        assert problem is not None and "did not finish" in problem
        assert len(liveview._ABANDONED) == 1
    finally:
        gate.set()
        import rerun

        rerun._register_shutdown() if hasattr(rerun, "_register_shutdown") else None


# --------------------------------------------------------------------------- 3. merge duplicates by content

def _same_trial_other_run(src_file: Path, dst_file: Path) -> None:
    """The same trial recorded by another run: equal data and draws, other time stamps and run attributes."""
    dst_file.parent.mkdir(parents=True, exist_ok=True)
    dst_file.write_bytes(src_file.read_bytes())
    with h5py.File(dst_file, "r+") as f:
        f.attrs["started_at"] = "2031-01-01T00:00:00+00:00"
        f.attrs["software_version"] = "9.9.9"
        for name in ("time", "timing/scheduled", "timing/actual", "scale/time", "bottle/time"):
            if name in f and f[name].shape[0]:                 # another clock's jitter
                f[name][...] = f[name][...] + 1e-4


def test_merge_refuses_the_same_trial_from_two_runs(src, tmp_path, capsys):
    run2 = tmp_path / "run2"
    _same_trial_other_run(src / "episode_0001.hdf5", run2 / "episode_0000.hdf5")
    assert (run2 / "episode_0000.hdf5").read_bytes() != (src / "episode_0001.hdf5").read_bytes()
    assert content_digest(run2 / "episode_0000.hdf5") == content_digest(src / "episode_0001.hdf5")
    out = tmp_path / "m"
    assert main(["merge", str(src), str(run2), "--out", str(out)]) == 2
    line = _err_line(capsys)
    assert "same trial" in line and "run2/episode_0000.hdf5" in line and "src/episode_0001.hdf5" in line
    assert not out.exists()
    assert main(["merge", str(src), str(run2), "--out", str(out), "--drop-duplicates"]) == 0
    printed = " ".join(capsys.readouterr().out.split())
    assert "dropped" in printed and "run2/episode_0000.hdf5" in printed
    m = read_manifest(out)
    assert len(list_episodes(out)) == 3 and len(m["dropped_duplicates"]) == 1


def test_a_changed_sample_or_draw_is_not_a_duplicate(src, tmp_path):
    other = tmp_path / "other"
    _same_trial_other_run(src / "episode_0000.hdf5", other / "episode_0000.hdf5")
    with h5py.File(other / "episode_0000.hdf5", "r+") as f:
        f["observations/pressure"][5] = f["observations/pressure"][5] + 1.0
    _same_trial_other_run(src / "episode_0001.hdf5", other / "episode_0001.hdf5")
    with h5py.File(other / "episode_0001.hdf5", "r+") as f:
        f.attrs["setpoint"] = float(f.attrs["setpoint"]) + 1.0
    r = merge([src, other], tmp_path / "m")
    assert r.trials == 5 and r.dropped == []


def test_two_collect_runs_with_the_same_seed(tmp_path, capsys):
    """End to end: the case of the issue (files whose bytes differ only by time stamps)."""
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        assert main(["collect", "--agent", "pi", "--trials", "1", "--out", str(d), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["merge", str(a), str(b), "--out", str(tmp_path / "m")]) == 2
    assert "same trial" in _err_line(capsys)
    assert main(["merge", str(a), str(b), "--out", str(tmp_path / "m"), "--drop-duplicates"]) == 0
    assert len(list_episodes(tmp_path / "m")) == 1


# --------------------------------------------------------------------------- 4. inconsistent trial files

def _break(path: Path, how: str) -> None:
    with h5py.File(path, "r+") as f:
        if how == "short images":            # a kill while images were written: fewer frames than steps
            img = f["observations/images/wrist"][...]
            del f["observations/images/wrist"]
            f.create_dataset("observations/images/wrist", data=img[: len(img) // 2])
        elif how == "no pressure":
            del f["observations/pressure"]
        elif how == "string time":
            t = f["time"][...]
            del f["time"]
            f.create_dataset("time", data=np.array([str(x).encode() for x in t]))


@pytest.mark.parametrize("how", ["short images", "no pressure", "string time"])
def test_an_inconsistent_file_is_left_out_by_name(tmp_path, capsys, how):
    src = tmp_path / "src"
    write_dataset(src, 3)
    bad = src / "episode_0001.hdf5"
    _break(bad, how)
    refs, broken = find_trials([src])
    assert [r.path.name for r in refs] == ["episode_0000.hdf5", "episode_0002.hdf5"]
    assert [p for p, _ in broken] == [bad]
    for argv, check in (
        (["merge", str(src), "--out", str(tmp_path / "m")], lambda: len(list_episodes(tmp_path / "m")) == 2),
        (["export", str(src), "--format", "act", "--out", str(tmp_path / "a")],
         lambda: sorted(p.name for p in (tmp_path / "a").glob("episode_*")) == ["episode_0.hdf5", "episode_1.hdf5"]),
        (["export", str(src), "--format", "lerobot", "--out", str(tmp_path / "l"), "--include-incomplete"],
         lambda: (tmp_path / "l" / "meta" / "info.json").exists()),
    ):
        assert main(argv) == 0, argv
        printed = " ".join(capsys.readouterr().out.split())
        assert f"left out {bad}" in printed and "not a usable trial file" in printed, printed
        assert check(), argv
    assert read_manifest(tmp_path / "m")["left_out"][0]["file"] == str(bad)


def test_only_broken_files_is_no_trials(tmp_path, capsys):
    src = tmp_path / "src"
    write_dataset(src, 1)
    _break(src / "episode_0000.hdf5", "no pressure")
    assert main(["merge", str(src), "--out", str(tmp_path / "m")]) == 2
    line = _err_line(capsys)
    assert "no trials to merge" in line and "episode_0000.hdf5" in line
    assert not (tmp_path / "m").exists()


# --------------------------------------------------------------------------- 5. non-finite values

@pytest.mark.parametrize("fmt", ["lerobot", "act"])
@pytest.mark.parametrize("name,value", [("observations/qpos", np.inf), ("action", np.nan)])
def test_non_finite_state_or_action_is_refused_naming_the_trial(tmp_path, capsys, fmt, name, value):
    """A LeRobot export with inf in qpos used to write `null` statistics, exit 0."""
    src = tmp_path / "src"
    write_dataset(src, 2)
    bad = src / "episode_0001.hdf5"
    with h5py.File(bad, "r+") as f:
        ds = f[name]
        row = ds[7]
        row[0] = value
        ds[7] = row
    out = tmp_path / "out"
    assert main(["export", str(src), "--format", fmt, "--out", str(out)]) == 2
    line = _err_line(capsys)
    assert str(bad) in line and "non-finite" in line and name in line
    assert not out.exists() and _hidden_leftovers(tmp_path) == []
    with pytest.raises(ExportError, match="non-finite"):
        if fmt == "act":
            from squeezelab.export.act import export_act
            export_act([src], tmp_path / "out2")
        else:
            from squeezelab.export.lerobot import export_lerobot
            export_lerobot([src], tmp_path / "out2")


# --------------------------------------------------------------------------- 6. full disk, read-only folder

@pytest.fixture(scope="module")
def big_src(tmp_path_factory):
    d = tmp_path_factory.mktemp("big") / "src"
    write_dataset(d, 3, lengths=[120] * 3, image_shape=(48, 64))
    return d


def _on_tmpfs(mnt: Path, argv: list[str], *, size_k: int = 32, read_only: bool = False) -> subprocess.CompletedProcess:
    mnt.mkdir(parents=True, exist_ok=True)
    cmd = " ".join(shlex.quote(str(a)) for a in [SQUEEZELAB, *argv])
    inner = f"mount -t tmpfs -o size={size_k}k none {shlex.quote(str(mnt))} || exit 97; "
    if read_only:
        inner += f"mount -o remount,ro {shlex.quote(str(mnt))} || exit 97; "
    inner += f"{cmd}; rc=$?; ls -A {shlex.quote(str(mnt))} > {shlex.quote(str(mnt.parent / 'left.txt'))}; exit $rc"
    env = {**os.environ, "COLUMNS": "400"}
    p = subprocess.run(["unshare", "-m", "sh", "-c", inner], capture_output=True, text=True, timeout=240, env=env)
    if p.returncode == 97:
        pytest.skip("mount not permitted (needs root and unshare -m)")
    return p


DISK_CASES = {
    "export act": lambda s, m: ["export", str(s), "--format", "act", "--out", str(m / "out")],
    "export lerobot": lambda s, m: ["export", str(s), "--format", "lerobot", "--out", str(m / "out")],
    "merge": lambda s, m: ["merge", str(s), "--out", str(m / "out")],
    "view --save": lambda s, m: ["view", str(s / "episode_0000.hdf5"), "--save", str(m / "out")],
}


@pytest.mark.e2e
@pytest.mark.parametrize("case", sorted(DISK_CASES))
@pytest.mark.parametrize("fault", ["full", "read-only"])
def test_full_or_read_only_disk_is_one_line_and_leaves_nothing(big_src, tmp_path, case, fault):
    """A full disk gave an av.error.OSError traceback (lerobot), a segfault rc 139 (act),
    a traceback (merge, view --save); a read-only folder tracebacks."""
    mnt = tmp_path / "mnt"
    p = _on_tmpfs(mnt, DISK_CASES[case](big_src, mnt), read_only=fault == "read-only")
    err = p.stderr.strip()
    assert p.returncode == 1, (p.returncode, err[-2000:])
    assert "Traceback" not in err and len(err.splitlines()) == 1, err[-2000:]
    assert str(mnt / "out") in " ".join(err.split())
    assert ("no space left on device" if fault == "full" else "read-only file system") in err
    left = (tmp_path / "left.txt").read_text().split()
    assert [x for x in left if not x.endswith(".lock")] == [], left       # nothing under OUT, no temporary


@pytest.mark.e2e
def test_collect_view_rrd_on_a_full_disk(tmp_path):
    """`--view rrd:` on a full disk left a truncated .rrd ("Missing RRD footer") under its name, exit 0."""
    mnt = tmp_path / "mnt"
    out = tmp_path / "trials"
    p = _on_tmpfs(mnt, ["collect", "--agent", "pi", "--trials", "1", "--out", str(out), "--quiet",
                        "--view", f"rrd:{mnt / 'live.rrd'}"], size_k=256)
    err = p.stderr.strip()
    assert p.returncode == 1, (p.returncode, err[-2000:])
    assert "Traceback" not in err and str(mnt / "live.rrd") in " ".join(err.split()), err[-2000:]
    assert "no space left on device" in err
    left = (tmp_path / "left.txt").read_text().split()
    assert [x for x in left if not x.endswith(".lock")] == [], left
    assert len(list_episodes(out)) == 1                     # the trial itself is kept
