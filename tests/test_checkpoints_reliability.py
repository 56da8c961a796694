"""Checkpoints that always resume (issue 24, part 3): a last.pt with every best.pt, --resume from
either, one writer per folder, SIGHUP like SIGTERM, temporaries cleaned, the weights' hash checked
at load, and a full disk or a read-only folder ending a training in one line."""

from __future__ import annotations

import io
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from rich.console import Console  # noqa: E402

from squeezelab.agents.act.checkpoint import (  # noqa: E402
    CheckpointError, load_checkpoint, remove_temporaries, save_checkpoint,
)
from squeezelab.cli import main  # noqa: E402
from squeezelab.episodes import list_episodes  # noqa: E402
from squeezelab.outputs import OutputWriteError  # noqa: E402
from squeezelab.training import act as train_mod  # noqa: E402
from squeezelab.training.act import TrainError, TrainOptions  # noqa: E402
from fakes.act import tiny, tiny_toml, train_tiny  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _train(data: Path, out: Path, **kw) -> tuple[train_mod.TrainResult, str]:
    """A tiny training whose console output is returned with the result."""
    buf = io.StringIO()
    steps = kw.pop("steps", None)
    resume = kw.pop("resume", False)
    r = train_mod.train(TrainOptions(datasets=[data], out=out, cfg=tiny(**kw), steps=steps, resume=resume,
                                     quiet=True, console=Console(file=buf, width=400)))
    return r, buf.getvalue()


def _member_data_span(path: Path, largest: bool = True, name_part: str = "data/") -> tuple[int, int]:
    """(offset, size) of the stored bytes of the largest (or smallest) tensor member of a checkpoint."""
    with zipfile.ZipFile(path) as z:
        infos = [i for i in z.infolist() if name_part in i.filename and i.file_size > 0]
        info = max(infos, key=lambda i: i.file_size) if largest else min(infos, key=lambda i: i.file_size)
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        head = f.read(30)
    name_len = int.from_bytes(head[26:28], "little")
    extra_len = int.from_bytes(head[28:30], "little")
    return info.header_offset + 30 + name_len + extra_len, info.file_size


def _damage(path: Path, offset: int, n: int = 4096) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        old = f.read(n)
        f.seek(offset)
        f.write(bytes((b ^ 0x5A) for b in old))     # every byte changed


# ---------------------------------------------------------------------------
# 1. a last.pt whenever there is a best.pt; --resume from either
# ---------------------------------------------------------------------------


def test_no_best_pt_without_a_last_pt(act_data, tmp_path, monkeypatch):
    """With val_every < save_every (the defaults: 250 < 500) the first best.pt used to come before
    any last.pt; a run killed between them could be neither resumed nor started afresh."""
    out = tmp_path / "ck"
    seen: list[tuple[str, bool]] = []
    real = train_mod.save_checkpoint

    def spy(path, *a, **k):
        path = Path(path)
        seen.append((path.name, (out / "last.pt").is_file()))
        return real(path, *a, **k)

    monkeypatch.setattr(train_mod, "save_checkpoint", spy)
    train_tiny(act_data, out, steps=2, val_every=1, save_every=1000)
    bests = [has_last for name, has_last in seen if name == "best.pt"]
    assert bests and all(bests), seen               # every best.pt was written after a last.pt existed
    assert seen[0][0] == "last.pt"
    # one last.pt per step at most where a best.pt's and the end's fall on the same step
    assert [n for n, _ in seen].count("last.pt") <= 2, seen


@pytest.mark.slow
@pytest.mark.timeout(60)          # 14 s loaded
def test_resume_from_a_folder_with_only_best_pt(act_data, tmp_path):
    out = tmp_path / "ck"
    train_tiny(act_data, out, steps=2, val_every=1, save_every=1000)
    (out / "last.pt").unlink()                      # what an older version left when it was killed
    with pytest.raises(TrainError, match="already holds checkpoints"):
        train_tiny(act_data, out, steps=4)          # a fresh start still never overwrites a run
    r, said = _train(act_data, out, steps=4, resume=True)
    assert r.step == 4
    assert "has no last.pt: continuing from best.pt (step" in said and "fresh optimiser" in said
    last = load_checkpoint(out / "last.pt")
    assert last.meta["step"] == 4 and last.optimizer is not None
    r, _ = _train(act_data, out, steps=5, resume=True)      # and then from last.pt as usual
    assert r.step == 5


def test_resume_with_no_checkpoint_at_all(act_data, tmp_path):
    with pytest.raises(TrainError, match=r"--resume: no last.pt \(nor best.pt\) in .*nothing to continue"):
        train_tiny(act_data, tmp_path / "empty", steps=2, resume=True)


def test_cli_resume_from_best_only_exit_0(act_data, act_ckpt, tmp_path, capsys):
    out = tmp_path / "ck"
    shutil.copytree(act_ckpt, out)
    (out / "last.pt").unlink()
    assert main(["train", str(act_data), "--out", str(out), "--resume", "--steps", "5", "-q"]) == 0
    text = capsys.readouterr()
    assert "continuing from best.pt" in text.out + text.err
    assert load_checkpoint(out / "last.pt").meta["step"] == 5


def test_out_naming_a_file_is_refused_exit_2(act_data, tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    assert main(["train", str(act_data), "--out", str(f), "--steps", "1", "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--out {f} is a file" in err, err
    assert f.read_text() == "mine"


# ---------------------------------------------------------------------------
# 2. one writer per checkpoint folder; 3. SIGHUP like SIGTERM
# ---------------------------------------------------------------------------


def _start_long_training(act_data: Path, tmp_path: Path, out: Path) -> subprocess.Popen:
    cfg = tiny_toml(tmp_path / "tiny.toml", save_every=2, val_every=1000, steps=100000)
    return subprocess.Popen([sys.executable, "-m", "squeezelab", "train", str(act_data), "--out", str(out),
                             "--config", str(cfg), "-q"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _wait_for(proc: subprocess.Popen, path: Path, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, f"training never wrote {path}"
        time.sleep(0.2)


@pytest.mark.realtime
@pytest.mark.e2e
@pytest.mark.timeout(60)          # 12 s loaded
def test_second_writer_refused_and_sighup_saves_last(act_data, tmp_path, capsys):
    out = tmp_path / "ck"
    proc = _start_long_training(act_data, tmp_path, out)
    try:
        _wait_for(proc, out / "last.pt")
        # a second training into the same folder, while the first runs: refused, naming the holder
        assert main(["train", str(act_data), "--out", str(out), "--steps", "3", "-q"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        assert "is being written by another training" in err and f"pid {proc.pid}" in err, err
        assert main(["train", str(act_data), "--out", str(out), "--resume", "--steps", "3", "-q"]) == 2
        assert f"pid {proc.pid}" in capsys.readouterr().err
        # a closed terminal: stop at the end of the step, save last.pt, exit as for SIGTERM
        before = load_checkpoint(out / "last.pt").meta["step"]
        proc.send_signal(signal.SIGHUP)
        output, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, output
    assert "SIGHUP: stopped at step" in output and "Traceback" not in output
    ck = load_checkpoint(out / "last.pt")
    assert ck.optimizer is not None and ck.meta["step"] >= before
    stopped = int(output.split("SIGHUP: stopped at step ")[1].split(";")[0])
    assert ck.meta["step"] == stopped                  # the step it stopped at, not the last periodic save
    # the lock went with the process: the folder is free again
    assert main(["train", str(act_data), "--out", str(out), "--resume", "--steps", str(stopped + 1), "-q"]) == 0


def test_stop_flag_covers_sighup():
    flag = train_mod.StopFlag()
    with flag.installed():
        assert signal.getsignal(signal.SIGHUP) == flag._handler
        os.kill(os.getpid(), signal.SIGHUP)
        for _ in range(100):
            if flag.requested:
                break
            time.sleep(0.01)
    assert flag.requested and flag.signal_name == "SIGHUP"
    assert signal.getsignal(signal.SIGHUP) != flag._handler


# ---------------------------------------------------------------------------
# 4. temporary files cleaned
# ---------------------------------------------------------------------------


def test_leftover_temporaries_removed_under_the_lock(act_data, act_ckpt, tmp_path):
    out = tmp_path / "ck"
    shutil.copytree(act_ckpt, out)
    killed = out / ".last.pt.4242.tmp"                      # what a SIGKILL during a save leaves
    killed.write_bytes(b"\0" * 1000)
    (out / "budget-0000002").mkdir()
    snap_tmp = out / "budget-0000002" / ".best.pt.77.tmp"
    snap_tmp.write_bytes(b"x")
    keep = out / "notes.txt"
    keep.write_text("mine")
    r, said = _train(act_data, out, steps=5, resume=True)
    assert r.step == 5
    assert not killed.exists() and not snap_tmp.exists() and keep.read_text() == "mine"
    assert f"removed {killed}" in said and "left by a save that was killed" in said
    assert not list(out.glob(".*.tmp"))


def test_a_failed_save_removes_its_temporary(tmp_path, monkeypatch):
    from squeezelab.agents.act import checkpoint as ck_mod

    target = tmp_path / "last.pt"
    target.write_bytes(b"the previous one")

    def broken_save(obj, f):
        f.write(b"half a checkpoint")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 1024 vs 918")

    monkeypatch.setattr(ck_mod.torch, "save", broken_save)
    with pytest.raises(OutputWriteError, match=r"last.pt: could not save the checkpoint") as e:
        save_checkpoint(target, {"w": torch.zeros(3)}, {"step": 1})
    assert "\n" not in str(e.value)
    assert target.read_bytes() == b"the previous one"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


def test_remove_temporaries_only_touches_checkpoint_temporaries(tmp_path):
    for name in (".last.pt.1.tmp", ".best.pt.22.tmp", "best.pt", "last.pt", ".x.tmp", "a.pt.tmp", "keep.txt"):
        (tmp_path / name).write_bytes(b"1")
    notes = remove_temporaries(tmp_path)
    assert len(notes) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [".x.tmp", "a.pt.tmp", "best.pt", "keep.txt", "last.pt"]


# ---------------------------------------------------------------------------
# 5. the weights' hash checked at load; 7. eval refuses a damaged checkpoint
# ---------------------------------------------------------------------------


def test_damaged_weights_are_refused_in_one_line(act_ckpt, tmp_path):
    f = tmp_path / "best.pt"
    shutil.copy(act_ckpt / "best.pt", f)
    recorded = load_checkpoint(f).checkpoint_id
    offset, size = _member_data_span(f)
    assert size > 3 * 4096
    _damage(f, offset + size // 2)                    # 4 KB in the middle of the largest tensor
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(f)
    msg = str(e.value)
    assert msg.startswith(f"{f}: damaged checkpoint (weights hash ") and f"checkpoint_id {recorded}" in msg
    assert "\n" not in msg


def test_damage_at_a_zip_header_is_refused_as_damaged(act_ckpt, tmp_path):
    """A damaged zip record header (not tensor data): PyTorch fails; our line says it is damaged."""
    f = tmp_path / "best.pt"
    shutil.copy(act_ckpt / "best.pt", f)
    offset, _ = _member_data_span(f)
    with zipfile.ZipFile(f) as z:
        info = max((i for i in z.infolist() if "data/" in i.filename), key=lambda i: i.file_size)
    _damage(f, info.header_offset, 30)
    with pytest.raises(CheckpointError, match="damaged") as e:
        load_checkpoint(f)
    assert "\n" not in str(e.value)


def test_damaged_optimiser_state_is_refused(tmp_path):
    f = tmp_path / "last.pt"
    meta = {k: {} for k in ("config", "model_spec", "stats", "observation", "datasets")}
    meta.update(trained_on="pi", step=1, software_version="x")
    opt = {"state": {0: {"step": torch.tensor(3.0), "exp_avg": torch.randn(400_000)}},
           "param_groups": [{"lr": 1e-3, "betas": (0.9, 0.999), "params": [0], "fused": None}]}
    save_checkpoint(f, {"w": torch.ones(4)}, meta, optimizer=opt, rng={"torch": torch.get_rng_state()})
    ck = load_checkpoint(f)                                   # a whole file loads, with its state
    torch.testing.assert_close(ck.optimizer["state"][0]["exp_avg"], opt["state"][0]["exp_avg"])
    offset, size = _member_data_span(f)                       # the largest tensor: exp_avg
    assert size == 1_600_000                                   # over 1 MB: no zip CRC pre-check
    _damage(f, offset + size // 2)
    with pytest.raises(CheckpointError, match=r"damaged checkpoint \(optimiser state hash .* does not match"):
        load_checkpoint(f)


def test_resume_from_a_damaged_last_pt_is_refused(act_data, act_ckpt, tmp_path):
    out = tmp_path / "ck"
    shutil.copytree(act_ckpt, out)
    offset, size = _member_data_span(out / "last.pt")
    _damage(out / "last.pt", offset + size // 2)
    with pytest.raises(TrainError, match=r"--resume: .*last.pt: damaged checkpoint .*move it aside to continue "
                                         r"from best.pt"):
        train_tiny(act_data, out, steps=6, resume=True)


def test_eval_of_a_damaged_checkpoint_writes_no_trial(act_ckpt, tmp_path, capsys):
    ck = tmp_path / "ck"
    ck.mkdir()
    shutil.copy(act_ckpt / "best.pt", ck / "best.pt")
    offset, size = _member_data_span(ck / "best.pt")
    _damage(ck / "best.pt", offset + size // 2)
    e = tmp_path / "e"
    assert main(["eval", "--checkpoint", str(ck), "--trials", "1", "--out", str(e), "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "damaged checkpoint (weights hash" in err, err
    assert not e.exists() or not list_episodes(e)


# ---------------------------------------------------------------------------
# 6. full disk and read-only folder during train (real file systems, own mount namespace)
# ---------------------------------------------------------------------------


def _in_mount_namespace(script: str) -> subprocess.CompletedProcess:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.skip("needs root and unshare -m for a private tmpfs")
    p = subprocess.run(["unshare", "-m", "sh", "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    if p.returncode == 97:
        pytest.skip(f"mount not permitted here: {p.stderr.strip()}")
    return p


@pytest.mark.e2e
@pytest.mark.timeout(60)          # 15 s loaded
def test_full_disk_and_read_only_folder_during_train(act_data, tmp_path):
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    cfg = tiny_toml(tmp_path / "tiny.toml", save_every=1, val_every=1, steps=3)
    q = shlex.quote
    train = f"{q(sys.executable)} -m squeezelab train {q(str(act_data))} --config {q(str(cfg))} -q --out"
    script = (
        f"mount -t tmpfs -o size=4m none {q(str(mnt))} || exit 97; "
        # a full disk: the lock file fits, the first checkpoint (tens of MB) does not
        f"{train} {q(str(mnt / 'full'))} >{q(str(tmp_path / 'full.log'))} 2>&1; "
        f"echo $? >{q(str(tmp_path / 'full.rc'))}; "
        f"ls -A {q(str(mnt / 'full'))} >{q(str(tmp_path / 'full.ls'))}; "
        # a read-only checkpoint folder (its parent writable: the lock is taken, the save fails)
        f"mount -o remount,size=512m {q(str(mnt))} && mkdir {q(str(mnt / 'ro'))} && "
        f"mount --bind {q(str(mnt / 'ro'))} {q(str(mnt / 'ro'))} && "
        f"mount -o remount,bind,ro {q(str(mnt / 'ro'))} || exit 97; "
        f"{train} {q(str(mnt / 'ro'))} >{q(str(tmp_path / 'ro.log'))} 2>&1; echo $? >{q(str(tmp_path / 'ro.rc'))}; "
        f"ls -A {q(str(mnt / 'ro'))} >{q(str(tmp_path / 'ro.ls'))}; "
        # a read-only file system: not even the lock can be taken
        f"mount -o remount,ro {q(str(mnt))} || exit 97; "
        f"{train} {q(str(mnt / 'rofs'))} >{q(str(tmp_path / 'rofs.log'))} 2>&1; "
        f"echo $? >{q(str(tmp_path / 'rofs.rc'))}; "
    )
    p = _in_mount_namespace(script)
    assert p.returncode == 0, p.stderr

    def result(name: str) -> tuple[int, str, list[str]]:
        ls = tmp_path / f"{name}.ls"
        return (int((tmp_path / f"{name}.rc").read_text()), (tmp_path / f"{name}.log").read_text(),
                ls.read_text().split() if ls.exists() else [])

    rc, log, files = result("full")
    lines = [ln for ln in log.splitlines() if "error" in ln]
    assert rc == 1, log
    assert "Traceback" not in log and "inline_container" not in log, log
    assert len(lines) == 1 and f"{mnt / 'full' / 'last.pt'}: could not save the checkpoint (no space left on " \
        "device)" in lines[0], log
    assert files == [], files                      # no temporary, no partial checkpoint under a final name

    rc, log, files = result("ro")
    lines = [ln for ln in log.splitlines() if "error" in ln]
    assert rc == 1 and "Traceback" not in log, log
    assert len(lines) == 1 and f"{mnt / 'ro' / 'last.pt'}: could not save the checkpoint (read-only file " \
        "system)" in lines[0], log
    assert files == []

    rc, log, _ = result("rofs")
    assert rc == 1 and "Traceback" not in log, log
    assert f"{mnt / 'rofs'}: " in log and "read-only file system" in log
    assert len([ln for ln in log.splitlines() if ln.strip()]) == 1, log


@pytest.mark.realtime
@pytest.mark.e2e
def test_a_terminal_that_closes_stops_the_training_like_sigterm(act_data, tmp_path):
    """The window is closed (the pty's master goes away): SIGHUP to the run, and writes to the terminal
    fail with EIO.  The run (its progress bar on that terminal) stops at its step boundary, saves
    last.pt and exits 0."""
    import fcntl
    import pty
    import select
    import termios
    import threading

    cfg = tiny_toml(tmp_path / "tiny.toml", save_every=2, val_every=3, steps=100000)
    out = tmp_path / "ck"
    master, slave = pty.openpty()
    seen = bytearray()

    def become_the_terminals_session() -> None:
        fcntl.ioctl(0, termios.TIOCSCTTY, 0)

    proc = subprocess.Popen([sys.executable, "-m", "squeezelab", "train", str(act_data), "--out", str(out),
                             "--config", str(cfg)], cwd=ROOT, stdin=slave, stdout=slave, stderr=slave,
                            start_new_session=True, preexec_fn=become_the_terminals_session)
    os.close(slave)

    closing = threading.Event()

    def drain() -> None:                     # what the terminal shows (the progress bar), until it closes
        while not closing.is_set():
            if select.select([master], [], [], 0.1)[0]:
                try:
                    seen.extend(os.read(master, 65536))
                except OSError:
                    return

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        _wait_for(proc, out / "last.pt")
        time.sleep(0.5)
        closing.set()
        reader.join()
        os.close(master)                     # the window is closed: no read is in flight on it
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert b"train" in seen                  # the progress bar was on the terminal
    assert rc == 0, seen.decode(errors="replace")[-2000:]
    ck = load_checkpoint(out / "last.pt")
    assert ck.optimizer is not None and ck.meta["step"] >= 2
    assert not list(out.glob(".*.tmp"))


@pytest.mark.slow
@pytest.mark.skipif(not torch.distributed.is_available() or not torch.distributed.is_gloo_available(),
                    reason="no gloo backend")
def test_a_busy_folder_stops_every_torchrun_rank(act_data, tmp_path):
    """Under torchrun rank 0 alone takes the lock; refused, it must not leave rank 1 waiting in a collective."""
    from squeezelab.outputs import lock_output

    helper = tmp_path / "ddp_helper.py"
    helper.write_text("import sys\nfrom pathlib import Path\nfrom squeezelab.config import ACTConfig\n"
                      "from squeezelab.training.act import TrainOptions, train\n"
                      "train(TrainOptions(datasets=[Path(sys.argv[1])], out=Path(sys.argv[2]), quiet=True,\n"
                      "                   cfg=ACTConfig.tiny(steps=2, precision='fp32', batch_size=3)))\n")
    out = tmp_path / "ck"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    with lock_output(out.resolve(), "the other training"):
        r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                            str(helper), str(act_data), str(out)], cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=280)
    text = r.stdout + r.stderr
    assert r.returncode != 0, text[-3000:]
    assert "is being written by another training" in text and "the other training" in text, text[-3000:]
    assert "rank 0 could not lock the checkpoint folder" in text, text[-3000:]
    assert not out.exists()
