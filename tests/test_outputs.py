"""One output discipline (:mod:`squeezelab.outputs`) and the commands that write one artefact.

The module itself: a lock held by another process is refused naming it (and freed when that
process is killed), publishing never replaces without ``overwrite``, inputs are refused as
outputs, a killed run's leftovers are cleaned by the next run under the lock, the umask is
honoured, ``rename_noreplace`` never replaces.  Then the writers of one whole artefact --
``score --plot``, ``plot --out``, ``tune --out``, ``generalise --out``, ``sim calibrate --out``,
``calibrate-trigger``, ``sim fake-lab`` -- on busy, existing, input, full and read-only outputs
(the last two on a real tmpfs in a private mount namespace: ``unshare -m``, as root).
"""

from __future__ import annotations

import contextlib
import os
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from squeezelab import cli
from squeezelab.cli import main
from squeezelab.episodes import episode_name
from squeezelab.outputs import (
    OutputBusy, OutputRefused, OutputWriteError, check_not_input, lock_file_for, lock_output, publish_file,
    publish_folder, rename_noreplace,
)
from fakes.trials import RATE, write_trial

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def wide_console():
    """Rich wraps at 80 columns when not on a terminal; one line must stay one line."""
    saved = (cli.console._width, cli.err_console._width)
    cli.console.width = 400
    cli.err_console.width = 400
    yield
    cli.console._width, cli.err_console._width = saved


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "tests"), env.get("PYTHONPATH", "")])
    return env


@contextlib.contextmanager
def held_by_another_process(code: str) -> Iterator[subprocess.Popen]:
    """A Python child that runs ``code`` (which takes a lock), prints ``held`` and waits; killed after."""
    script = textwrap.dedent(code) + "\nimport sys\nprint('held', flush=True)\nsys.stdin.read()\n"
    p = subprocess.Popen([PY, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=_env())
    try:
        line = p.stdout.readline()
        assert line.strip() == "held", f"the holder did not start: {line!r}"
        yield p
    finally:
        p.kill()
        p.wait(10)


def holding_output(target: Path, command: str = "holder-under-test") -> contextlib.AbstractContextManager:
    return held_by_another_process(f"""
        from squeezelab.outputs import lock_output
        lock = lock_output({str(target)!r}, {command!r})
    """)


def _trial(path: Path, sigma_after: float = 10.0, nan_at: tuple[int, ...] = (), trial: int = 0) -> Path:
    t = np.arange(int(8.0 * RATE)) / RATE
    after = t >= 2.0
    n = int(after.sum())
    p = np.full(len(t), 104_000.0)
    p[after] = 101_000.0 + sigma_after * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    for i in nan_at:
        p[i] = np.nan
    st = np.arange(0.0, 8.0, 1 / 3.5)
    return write_trial(path, t, p, scale_time=st, scale_weight=np.maximum(0.0, 1.2 * (st - 1.0)), trial=trial)


def _dataset(folder: Path, n: int = 2) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        _trial(folder / episode_name(i), 10.0 + 5 * i, trial=i)
    return folder


def _err(capsys) -> str:
    cap = capsys.readouterr()
    return cap.err


def _one_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, text
    assert "Traceback" not in text
    return lines[0]


# ---------------------------------------------------------------------------
# squeezelab.outputs itself
# ---------------------------------------------------------------------------


def test_a_lock_held_by_another_process_is_refused_naming_it_and_freed_when_it_is_killed(tmp_path: Path) -> None:
    target = tmp_path / "out.png"
    with holding_output(target) as holder:
        with pytest.raises(OutputBusy) as e:
            lock_output(target)
        msg = str(e.value)
        assert str(target) in msg and f"pid {holder.pid}" in msg and "holder-under-test" in msg
        holder.send_signal(signal.SIGKILL)        # the kernel drops a flock with its process
        holder.wait(10)
        with lock_output(target) as mine:
            assert mine.held
            assert f"pid {os.getpid()}" in lock_file_for(target).read_text()
    assert lock_file_for(target) == tmp_path / ".out.png.lock"


def test_publish_file_refuses_an_existing_file_without_overwrite_and_replaces_it_with(tmp_path: Path) -> None:
    out = tmp_path / "a.txt"
    out.write_text("old")
    with pytest.raises(OutputRefused, match="exists; give a new --out"):
        with publish_file(out) as tmp:
            raise AssertionError("the block must not run")
    assert out.read_text() == "old"
    with publish_file(out, overwrite=True) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".a.txt.") and tmp.suffix == ".txt"
        assert not out.read_text() == "new"
        tmp.write_text("new")
        assert out.read_text() == "old"           # nothing under the final name until the end
    assert out.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".a.txt.lock", "a.txt"]


def test_a_failed_block_publishes_nothing_and_leaves_no_temporary(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "a.png"
    with pytest.raises(RuntimeError, match="drawing failed"):
        with publish_file(out) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("drawing failed")
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == [".a.png.lock"]
    folder = tmp_path / "f"
    with pytest.raises(KeyboardInterrupt):
        with publish_folder(folder) as tmp:
            (tmp / "x").write_text("x")
            raise KeyboardInterrupt
    assert not folder.exists() and sorted(p.name for p in tmp_path.iterdir()) == [".f.lock", "sub"]


def test_publish_folder_takes_an_empty_folder_refuses_a_full_one_and_replaces_only_with_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    out.mkdir()
    with publish_folder(out) as tmp:
        (tmp / "one").write_text("1")
    assert (out / "one").read_text() == "1"
    with pytest.raises(OutputRefused, match="exists"):
        with publish_folder(out):
            pass
    with publish_folder(out, overwrite=True) as tmp:
        (tmp / "two").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == ["two"]
    file_out = tmp_path / "file"
    file_out.write_text("x")
    with pytest.raises(OutputRefused, match="is a file"):
        with publish_folder(file_out, overwrite=True):
            pass


def test_a_dataset_folder_whose_own_lock_is_held_is_never_replaced(tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "episode_0000.hdf5").write_bytes(b"trial")
    with held_by_another_process(f"""
        import fcntl, os
        fd = os.open({str(ds / '.lock')!r}, os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, b"pid of a collect")
    """):
        with pytest.raises(OutputBusy, match="being written"):
            with publish_folder(ds, overwrite=True) as tmp:
                (tmp / "x").write_text("x")
    assert (ds / "episode_0000.hdf5").read_bytes() == b"trial"
    assert not list(tmp_path.glob(".ds.*.partial"))


@pytest.mark.parametrize("out, why", [
    ("data", "is one of the inputs"),
    ("data/sub/x.png", "is inside the input"),
    (".", "contains the input"),
])
def test_an_output_equal_to_inside_or_around_an_input_is_refused(tmp_path: Path, out: str, why: str) -> None:
    (tmp_path / "data" / "sub").mkdir(parents=True)
    with pytest.raises(OutputRefused, match=why):
        check_not_input(tmp_path / out, [tmp_path / "data"])
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "data")                # the real path counts, not the spelling
    with pytest.raises(OutputRefused, match="is inside the input"):
        check_not_input(link / "x.png", [tmp_path / "data"])
    check_not_input(tmp_path / "elsewhere.png", [tmp_path / "data"])


def _killed_in_the_middle(tmp_path: Path, what: str) -> None:
    """A child that gets to the middle of publishing ``what`` and is SIGKILLed there."""
    code = textwrap.dedent(f"""
        import os, signal
        from pathlib import Path
        from squeezelab.outputs import publish_file, publish_folder
        if {what!r} == "file":
            with publish_file(Path({str(tmp_path / 'a.png')!r})) as tmp:
                tmp.write_bytes(b"half a png")
                os.kill(os.getpid(), signal.SIGKILL)
        else:
            with publish_folder(Path({str(tmp_path / 'exp')!r})) as tmp:
                (tmp / "half").write_text("x")
                os.kill(os.getpid(), signal.SIGKILL)
    """)
    p = subprocess.run([PY, "-c", code], env=_env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == -signal.SIGKILL, p.stderr


def test_leftovers_of_a_killed_run_are_cleaned_by_the_next_one_under_the_lock(tmp_path: Path) -> None:
    _killed_in_the_middle(tmp_path, "file")
    _killed_in_the_middle(tmp_path, "folder")
    left = sorted(p.name for p in tmp_path.iterdir())
    assert not (tmp_path / "a.png").exists() and not (tmp_path / "exp").exists()
    assert any(n.startswith(".a.png.") and ".partial" in n for n in left), left
    assert any(n.startswith(".exp.") and n.endswith(".partial") for n in left), left
    notes: list[str] = []
    with publish_file(tmp_path / "a.png", notes=notes) as tmp:
        tmp.write_bytes(b"whole")
    with publish_folder(tmp_path / "exp", notes=notes) as tmp:
        (tmp / "whole").write_text("x")
    assert (tmp_path / "a.png").read_bytes() == b"whole" and (tmp_path / "exp" / "whole").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".a.png.lock", ".exp.lock", "a.png", "exp"]
    assert len(notes) == 2 and all("left by a run that died" in n for n in notes)


def test_an_old_version_moved_aside_by_a_killed_overwrite_is_put_back(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    aside = tmp_path / ".exp.old-99999"               # killed between moving aside and publishing
    aside.mkdir()
    (aside / "precious").write_text("kept")
    notes: list[str] = []
    with pytest.raises(OutputRefused, match="exists"):     # the old one is back, so it is not replaced
        with publish_folder(out, notes=notes):
            raise AssertionError("the block must not run")
    assert (out / "precious").read_text() == "kept" and not aside.exists()
    assert any("put back" in n for n in notes)


def test_outputs_take_the_umask(tmp_path: Path) -> None:
    old = os.umask(0o027)
    try:
        with publish_folder(tmp_path / "exp") as tmp:
            (tmp / "x").write_text("x")
        with publish_file(tmp_path / "f.txt") as tmp:
            tmp.write_text("x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "exp").stat().st_mode) == 0o750        # mkdtemp alone: 0700
    assert stat.S_IMODE((tmp_path / "f.txt").stat().st_mode) == 0o640      # mkstemp alone: 0600


def test_rename_noreplace_never_replaces(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    a.write_text("a")
    b.write_text("b")
    with pytest.raises(FileExistsError):
        rename_noreplace(a, b)
    assert a.read_text() == "a" and b.read_text() == "b"
    d1, d2 = tmp_path / "d1", tmp_path / "d2"
    d1.mkdir()
    d2.mkdir()                                          # even an empty folder is not replaced
    with pytest.raises(FileExistsError):
        rename_noreplace(d1, d2)
    assert d1.is_dir() and d2.is_dir()
    rename_noreplace(a, tmp_path / "c")
    assert not a.exists() and (tmp_path / "c").read_text() == "a"


# ---------------------------------------------------------------------------
# score --plot and plot --out
# ---------------------------------------------------------------------------


def test_score_plot_over_a_trial_file_or_inside_the_dataset_is_refused(tmp_path: Path, capsys) -> None:
    pytest.importorskip("matplotlib")
    ds = _dataset(tmp_path / "D")
    trial = ds / episode_name(0)
    before = trial.read_bytes()
    assert main(["score", str(ds), "--plot", str(trial)]) == 2
    assert "inside the input" in _one_line(_err(capsys))
    assert main(["score", str(ds), "--plot", str(trial), "--overwrite"]) == 2      # not even with --overwrite
    assert "inside the input" in _one_line(_err(capsys))
    assert main(["plot", str(trial), "--out", str(trial), "--overwrite"]) == 2
    assert "one of the inputs" in _one_line(_err(capsys))
    assert trial.read_bytes() == before
    assert sorted(p.name for p in ds.iterdir() if not p.name.startswith(".")) == [episode_name(0), episode_name(1)]


def test_score_plot_and_plot_out_replace_an_existing_figure_only_with_overwrite(tmp_path: Path, capsys) -> None:
    pytest.importorskip("matplotlib")
    ds = _dataset(tmp_path / "D")
    png = tmp_path / "h.png"
    png.write_bytes(b"someone's figure")
    assert main(["score", str(ds), "--plot", str(png)]) == 2
    assert "exists" in _err(capsys) and png.read_bytes() == b"someone's figure"
    assert main(["score", str(ds), "--plot", str(png), "--overwrite"]) == 0
    assert png.read_bytes()[:8] == PNG_MAGIC
    one = tmp_path / "one.png"
    assert main(["plot", str(ds / episode_name(0)), "--out", str(one)]) == 0
    first = one.read_bytes()
    assert main(["plot", str(ds / episode_name(1)), "--out", str(one)]) == 2
    assert one.read_bytes() == first
    assert main(["plot", str(ds / episode_name(1)), "--out", str(one), "--overwrite"]) == 0
    assert one.read_bytes() != first and one.read_bytes()[:8] == PNG_MAGIC
    capsys.readouterr()
    assert sorted(p.name for p in tmp_path.iterdir() if ".partial" in p.name) == []


def test_the_format_is_the_final_names_never_the_temporarys(tmp_path: Path, capsys) -> None:
    pytest.importorskip("matplotlib")
    ds = _dataset(tmp_path / "D")
    assert main(["score", str(ds), "--plot", str(tmp_path / "h.pdf")]) == 0
    assert (tmp_path / "h.pdf").read_bytes()[:5] == b"%PDF-"
    assert main(["plot", str(ds / episode_name(0)), "--out", str(tmp_path / "noext")]) == 0
    assert (tmp_path / "noext").read_bytes()[:8] == PNG_MAGIC          # no suffix: PNG
    assert main(["score", str(ds), "--plot", str(tmp_path / "h.xyz")]) == 2
    assert "cannot write .xyz figures" in capsys.readouterr().err
    assert not (tmp_path / "h.xyz").exists()


def test_score_plot_busy_is_refused_before_scoring(tmp_path: Path, capsys) -> None:
    ds = _dataset(tmp_path / "D")
    png = tmp_path / "h.png"
    with holding_output(png, "another score"):
        assert main(["score", str(ds), "--plot", str(png)]) == 2
    cap = capsys.readouterr()
    assert "another score" in cap.err and "Groups" not in cap.out          # refused before scoring
    assert not png.exists()


# ---------------------------------------------------------------------------
# score notes NaN samples
# ---------------------------------------------------------------------------


def test_score_notes_the_nan_samples_of_a_trial(tmp_path: Path, capsys) -> None:
    import json

    ds = tmp_path / "D"
    ds.mkdir()
    clean = _trial(ds / episode_name(0), 10.0)
    window = int(2.0 * RATE)
    bad = _trial(ds / episode_name(1), 10.0, nan_at=(3, window + 1, window + 4, window + 6), trial=1)
    assert main(["score", str(ds)]) == 0
    out = capsys.readouterr().out
    notes = [ln for ln in out.splitlines() if ln.startswith("note:")]
    assert len(notes) == 1 and str(bad) in notes[0] and str(clean) not in notes[0]
    assert "4 pressure sample(s) are NaN or infinite" in notes[0] and "3 of the" in notes[0]
    assert main(["score", str(ds), "--json"]) == 0
    cap = capsys.readouterr()
    d = json.loads(cap.out)
    t = {Path(x["path"]).name: x for x in d["trials"]}
    assert t[episode_name(1)]["nonfinite_samples"] == 4 and t[episode_name(1)]["nonfinite_in_window"] == 3
    assert t[episode_name(0)]["nonfinite_samples"] == 0
    # σ is over the finite samples only (the three NaNs in the window left out, not propagated)
    assert t[episode_name(1)]["sigma_pa"] == pytest.approx(10.0, rel=0.01)
    assert t[episode_name(1)]["samples"] == t[episode_name(0)]["samples"] - 3
    assert len(d["notes"]) == 1 and "note:" in cap.err and str(bad) in cap.err   # stdout stays JSON


# ---------------------------------------------------------------------------
# tune --out, generalise --out, sim calibrate --out: refused before anything runs
# ---------------------------------------------------------------------------


def test_tune_out_existing_input_or_busy_is_refused_before_the_rig_moves(tmp_path: Path, capsys) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text("[rig]\nname = \"mine\"\n")
    assert main(["tune", "--config", str(rig), "--out", str(rig), "--overwrite"]) == 2
    assert "one of the inputs" in _one_line(_err(capsys))
    assert rig.read_text() == "[rig]\nname = \"mine\"\n"
    old = tmp_path / "tuned.toml"
    old.write_text("# an earlier tune\n")
    assert main(["tune", "--out", str(old)]) == 2
    assert "exists" in _one_line(_err(capsys)) and old.read_text() == "# an earlier tune\n"
    with holding_output(tmp_path / "new.toml", "another tune"):
        assert main(["tune", "--out", str(tmp_path / "new.toml")]) == 2
    assert "another tune" in _one_line(_err(capsys))
    with holding_output(tmp_path / "keep", "another tune"):
        assert main(["tune", "--keep", str(tmp_path / "keep")]) == 2
    assert "another tune" in _one_line(_err(capsys))
    assert not (tmp_path / "new.toml").exists()


def test_tune_out_is_published_whole_and_a_refused_tune_leaves_nothing(tmp_path: Path, capsys) -> None:
    out = tmp_path / "tuned.toml"
    # a refused tune (no response from this orifice) exits 2 and leaves no config behind
    assert main(["tune", "--trials", "0", "--out", str(out), "--keep", str(tmp_path / "keep"),
                 "--set", "sim.bottle.orifice.diameter_mm=9"]) == 2
    assert "no response" in capsys.readouterr().err
    assert not out.exists() and [p.name for p in tmp_path.glob(".tuned.toml.*")] == [".tuned.toml.lock"]
    assert (tmp_path / "keep" / "identify").is_dir()       # --keep keeps what the refused tune ran
    assert main(["tune", "--trials", "0", "--out", str(out)]) == 0
    from squeezelab.config import load_config

    assert load_config(out).agents.pi.kp_mm_pa > 0
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".tuned")) == [".tuned.toml.lock"]


def test_generalise_and_calibrate_out_refuse_an_existing_or_input_folder(tmp_path: Path, capsys) -> None:
    old = tmp_path / "old"
    old.mkdir()
    (old / "keep.txt").write_text("earlier trials")
    assert main(["generalise", "--presets", "condiment-xanthan", "--out", str(old)]) == 2
    assert "exists" in _one_line(_err(capsys))
    assert main(["sim", "calibrate", "--out", str(old)]) == 2
    assert "exists" in _one_line(_err(capsys))
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    assert main(["generalise", "--presets", "condiment-xanthan", "--checkpoint", f"pi={ckpt}",
                 "--out", str(ckpt / "gen")]) == 2
    assert "inside the input" in _one_line(_err(capsys))
    with holding_output(tmp_path / "new", "another calibrate"):
        assert main(["sim", "calibrate", "--out", str(tmp_path / "new")]) == 2
    assert "another calibrate" in _one_line(_err(capsys))
    assert (old / "keep.txt").read_text() == "earlier trials" and not (tmp_path / "new").exists()


def test_sim_calibrate_out_holds_exactly_the_runs_trials(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cal"
    argv = ["sim", "calibrate", "--trials", "1", "--bottles", "1", "--out", str(out),
            "--set", "protocol.max_duration_s=12"]
    assert main(argv) == 0
    first = sorted(p.relative_to(out) for p in out.rglob("episode_*.hdf5"))
    assert first and (out / "pi").is_dir()
    assert main(argv) == 2                                   # not added to without --overwrite
    assert main([*argv, "--overwrite"]) == 0
    assert sorted(p.relative_to(out) for p in out.rglob("episode_*.hdf5")) == first
    assert not list(tmp_path.glob(".cal.*.partial"))


# ---------------------------------------------------------------------------
# calibrate-trigger: replaces the config, atomically and under its lock
# ---------------------------------------------------------------------------

RIG_TOML = """\
# my rig
[rig.trigger]
driver = "gello"
port = "{port}"
servo_id = 7
open_deg = 20.0
closed_deg = -22.0
"""


class _Operator:
    """stdin whose every Enter press first runs the next scripted action."""

    def __init__(self, actions: list) -> None:
        self.actions = list(actions)

    def readline(self, size: int = -1) -> str:
        if not self.actions:
            return ""
        self.actions.pop(0)()
        return "\n"


def test_calibrate_trigger_keeps_the_files_mode_and_link_and_refuses_a_busy_or_edited_config(
        tmp_path: Path, monkeypatch, capsys) -> None:
    pytest.importorskip("dynamixel_sdk")
    from fakes.fake_dynamixel import FakeDynamixelBus

    with FakeDynamixelBus(7) as bus:
        real = tmp_path / "configs" / "rig.toml"
        real.parent.mkdir()
        real.write_text(RIG_TOML.format(port=bus.port))
        real.chmod(0o640)
        link = tmp_path / "rig.toml"
        link.symlink_to(real)
        (real.parent / ".rig.toml.abc123.partial").write_text("a killed calibration's temporary")
        monkeypatch.setattr("sys.stdin", _Operator([lambda: bus.servo().set_degrees(31.5),
                                                    lambda: bus.servo().set_degrees(-17.25)]))
        assert main(["calibrate-trigger", "--config", str(link)]) == 0
        assert link.is_symlink() and "open_deg = 31.46" in real.read_text()
        assert stat.S_IMODE(real.stat().st_mode) == 0o640           # mkstemp alone: 0600
        assert sorted(p.name for p in real.parent.iterdir()) == [".rig.toml.lock", "rig.toml"]

        # a second calibration of the same file is refused before the operator is asked anything
        with holding_output(real, "calibrate-trigger"):
            monkeypatch.setattr("sys.stdin", _Operator([]))
            capsys.readouterr()
            assert main(["calibrate-trigger", "--config", str(link)]) == 2
        assert "being written" in _one_line(_err(capsys))

        # someone edits the file while the trigger is measured: their edit stays, nothing written
        def edit() -> None:
            bus.servo().set_degrees(-10.0)
            real.write_text(real.read_text() + "# edited meanwhile\n")

        monkeypatch.setattr("sys.stdin", _Operator([lambda: bus.servo().set_degrees(25.0), edit]))
        assert main(["calibrate-trigger", "--config", str(link)]) == 2
        assert "changed while the trigger was measured" in capsys.readouterr().err
        text = real.read_text()
        assert text.endswith("# edited meanwhile\n") and "open_deg = 31.46" in text


# ---------------------------------------------------------------------------
# sim fake-lab: OUT locked for the run
# ---------------------------------------------------------------------------


def test_fake_lab_out_is_locked_and_its_world_is_not_one_of_its_files(tmp_path: Path, capsys) -> None:
    pytest.importorskip("bleak")
    out = tmp_path / "lab"
    with holding_output(out, "another fake lab"):
        assert main(["sim", "fake-lab", "--out", str(out), "--", "config", "show"]) == 2
    assert "another fake lab" in _one_line(_err(capsys))
    out.mkdir()
    world = out / "fakelab.toml"
    world.write_text("seed = 3\n")
    assert main(["sim", "fake-lab", "--out", str(out), "--world", str(world)]) == 2
    assert "rewrites" in _one_line(_err(capsys)) and world.read_text() == "seed = 3\n"


# ---------------------------------------------------------------------------
# Full disk and read-only folder, for real: a tmpfs in a private mount namespace
# ---------------------------------------------------------------------------


def _can_mount() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    p = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=4k none /mnt"], capture_output=True)
    return p.returncode == 0


needs_mount = pytest.mark.skipif(not _can_mount(), reason="needs root and unshare -m (a private tmpfs)")


def _on_tmpfs(mnt: Path, argv: list[str], size_k: int, readonly: bool = False) -> tuple[int, str, list[str]]:
    """Run ``squeezelab ARGV`` with a ``size_k`` KiB tmpfs (read-only if asked) on ``mnt``; return
    (exit code, stderr, what is left on the tmpfs, dot files included)."""
    return _on_tmpfs_cmd(mnt, [PY, "-m", "squeezelab", *argv], size_k, readonly)


@pytest.mark.e2e
@needs_mount
def test_score_plot_on_a_full_disk_and_a_read_only_folder(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    ds = _dataset(tmp_path / "D")
    mnt = tmp_path / "mnt"
    rc, err, left = _on_tmpfs(mnt, ["score", str(ds), "--plot", str(mnt / "h.png")], size_k=8)
    line = _one_line(err)
    assert rc == 1 and str(mnt / "h.png") in line and "no space left on device" in line, err
    assert left == [".h.png.lock"]                            # no figure, no half of one
    rc, err, left = _on_tmpfs(mnt, ["score", str(ds), "--plot", str(mnt / "h.png")], size_k=64, readonly=True)
    line = _one_line(err)
    assert rc == 1 and str(mnt / "h.png") in line and "read-only file system" in line, err
    assert left == []
    rc, err, left = _on_tmpfs(mnt, ["plot", str(ds / episode_name(0)), "--out", str(mnt / "t.png")], size_k=8)
    assert rc == 1 and "no space left on device" in _one_line(err) and left == [".t.png.lock"]


@pytest.mark.e2e
@needs_mount
def test_tune_out_on_a_full_disk_and_a_read_only_folder(tmp_path: Path) -> None:
    mnt = tmp_path / "mnt"
    rc, err, left = _on_tmpfs(mnt, ["tune", "--trials", "0", "--out", str(mnt / "t.toml")], size_k=64,
                              readonly=True)
    line = _one_line(err)
    assert rc == 1 and str(mnt / "t.toml") in line and "read-only file system" in line, err
    assert left == []
    # one page: the lock file's holder line takes it, the tuned config finds no room
    rc, err, left = _on_tmpfs(mnt, ["tune", "--trials", "0", "--out", str(mnt / "t.toml")], size_k=4)
    line = _one_line(err)
    assert rc == 1 and str(mnt / "t.toml") in line and "no space left on device" in line, err
    assert left == [".t.toml.lock"]


def test_write_error_is_one_line_naming_the_final_path(tmp_path: Path) -> None:
    from squeezelab.plots import publish_figure

    def full(tmp: Path, fmt: str) -> None:
        tmp.write_bytes(b"half")
        raise OSError(28, "No space left on device", str(tmp))

    with pytest.raises(OutputWriteError) as e:
        publish_figure(full, tmp_path / "h.png")
    assert str(e.value) == f"{tmp_path / 'h.png'}: could not write (no space left on device)"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".h.png.lock"]


def _py_on_tmpfs(mnt: Path, code: str, size_k: int, readonly: bool = False) -> tuple[int, str, list[str]]:
    """As :func:`_on_tmpfs`, for a Python snippet (it may prepare the tmpfs before the fault)."""
    script = mnt.parent / f"{mnt.name}.py"
    script.write_text(textwrap.dedent(code))
    return _on_tmpfs_cmd(mnt, [PY, str(script)], size_k, readonly)


def _on_tmpfs_cmd(mnt: Path, cmd: list[str], size_k: int, readonly: bool) -> tuple[int, str, list[str]]:
    mnt.mkdir(parents=True, exist_ok=True)
    listing = mnt.parent / f"{mnt.name}.listing"
    q = shlex.quote
    inner = (f"mount -t tmpfs -o size={size_k}k none {q(str(mnt))} || exit 97; "
             + (f"mount -o remount,ro {q(str(mnt))} || exit 97; " if readonly else "")
             + f"{' '.join(q(a) for a in cmd)} </dev/null >/dev/null 2>{q(str(mnt.parent / 'stderr.txt'))}; rc=$?; "
             f"ls -A {q(str(mnt))} >{q(str(listing))}; exit $rc")
    p = subprocess.run(["unshare", "-m", "sh", "-c", inner], env={**_env(), "COLUMNS": "400"},
                       capture_output=True, text=True, timeout=300)
    assert p.returncode != 97, p.stderr
    return p.returncode, (mnt.parent / "stderr.txt").read_text(), listing.read_text().split()


@pytest.mark.e2e
@needs_mount
def test_calibrate_trigger_on_a_full_disk_keeps_the_old_config_whole(tmp_path: Path) -> None:
    mnt = tmp_path / "mnt"
    rc, err, left = _py_on_tmpfs(mnt, f"""
        import sys
        from pathlib import Path
        from squeezelab.cli.trigger import _write_atomically
        from squeezelab.outputs import OutputWriteError
        cfg = Path({str(mnt / 'rig.toml')!r})
        cfg.write_text("open_deg = 20.0\\n")
        filler = Path({str(mnt / 'filler')!r})
        try:
            with open(filler, "wb") as f:             # the rest of the disk
                while True:
                    f.write(b"x" * 4096)
                    f.flush()
        except OSError:
            pass
        try:
            _write_atomically(cfg, "open_deg = 31.5\\n" + "# " + "x" * 20000 + "\\n")
        except OutputWriteError as e:
            print(e, file=sys.stderr)
        assert cfg.read_text() == "open_deg = 20.0\\n", cfg.read_text()
        filler.unlink()
        sys.exit(1)
    """, size_k=32)
    line = _one_line(err)
    assert rc == 1 and line == f"{mnt / 'rig.toml'}: could not write (no space left on device)", err
    assert left == ["rig.toml"]                                 # the old config, and no temporary


@pytest.mark.e2e
@needs_mount
def test_reproduce_on_a_read_only_folder(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    mnt = tmp_path / "mnt"
    rc, err, left = _on_tmpfs(mnt, ["reproduce", "--profile", "quick", "--out", str(mnt / "s")], size_k=64,
                              readonly=True)
    line = _one_line(err)
    assert rc == 1 and str(mnt / "s") in line and "read-only file system" in line, err
    assert left == []


def _fake_lab_runs() -> bool:
    try:
        import bleak  # noqa: F401
        import pyrealsense2  # noqa: F401    (needs libusb: a machine without it cannot start the lab)
    except ImportError:
        return False
    return True


@pytest.mark.e2e
@needs_mount
@pytest.mark.skipif(not _fake_lab_runs(), reason="the fake lab's SDKs (bleak, pyrealsense2 + libusb) do not load here")
def test_fake_lab_on_a_full_folder(tmp_path: Path) -> None:
    mnt = tmp_path / "mnt"
    # one page: the lock file's holder line takes it, the lab's rig config finds no room
    rc, err, left = _on_tmpfs(mnt, ["sim", "fake-lab", "--out", str(mnt / "lab"), "--", "config", "show"],
                              size_k=4)
    line = _one_line(err)
    assert rc == 1 and str(mnt / "lab") in line and "no space left on device" in line, err
