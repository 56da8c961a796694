"""The crash-point sweep: kill a command at each of its write-family system calls, start again, check.

    .venv/bin/python benchmarks/crashpoints.py                     # every crash point (a benchmark)
    .venv/bin/python benchmarks/crashpoints.py --sample 5          # 5 evenly spaced points per scenario (CI)
    .venv/bin/python benchmarks/crashpoints.py --scenario collect --json points.json --keep /tmp/cp

After the crash-consistency tests of ALICE (Pillai et al., "All File Systems Are Not
Created Equal", OSDI 2014) and SQLite's crash tests: a real ``squeezelab`` command runs
under ``strace``, which kills it (SIGKILL, delivered on entry to the call, so the call
itself never happens) at exactly one of its write-family system calls -- ``write``,
``pwrite64``, ``fsync``, ``ftruncate``, ``rename``, ``link``, ``unlink`` and the variants
the C library and Python use for them (``writev``, ``pwritev``, ``fdatasync``, ``renameat``,
``renameat2``, ``linkat``, ``unlinkat``).  Then the command (or the recovery) is started
again, and the result is checked by a reader that is independent of squeezelab: this
file never imports it; it reads the trial files with h5py, the manifest with json and
the checkpoints with ``torch.load(weights_only=True)``.

Scenarios:

* **collect** -- ``squeezelab collect --agent pi --trials 1`` (simulated rig, virtual clock,
  a 24x32 camera, 4 s of regulation, a write every 15 steps) into a folder that already
  holds one finished trial; killed at each call that touches the work folder; then the
  same command again (it recovers the leftover, then collects a trial of its own);
* **recovery** -- the start that follows such a kill (the same command, finding a
  leftover: killed half-way through the trial's writes, at the last write before the
  trial is published (the writer's final close), at the publish, just after it), killed
  at each call of its recovery (the calls before its own new trial file); then the same
  command once more;
* **checkpoint** -- a tiny ``squeezelab train`` (4 steps, a validation and a save every
  2), killed at each call of its first saves (``best.pt`` and ``last.pt`` at step 2);
  then ``train --resume`` when a checkpoint is there, else the same command again.

How a crash point is aimed.  ``strace -e inject=SYSCALL:signal=KILL:when=N`` counts the
calls of each system call *per syscall and per thread* (``man strace``: "Accounting of
syscalls that are subject to injection is done per syscall and per tracee"), so the N-th
write-family call of the whole process cannot be named directly.  A counting run (run
twice, to tell the stable file names from those that differ per run: a pid, a random
suffix) records every call in order; each call in scope becomes the point
``(syscall, path, N)``: with ``-P PATH`` when the path is stable (strace then counts only
the calls on that path), else ``(syscall, N)`` over all paths of its thread.  A point
that strace's counting cannot reach alone (another thread or a child process makes its
N-th call of that syscall first) is counted, and not tried.  Each injected run logs
the call it was killed at; a run that ends without being killed is "not reached".

The check of each result:

* every ``episode_*.hdf5``: every per-step dataset as long as ``/time``; ``/scale/*`` and
  ``/bottle/*`` each of one length; ``/time`` non-decreasing, starting at the regulation
  (at the first ``phase == 1`` step ``/time`` and ``/timing/scheduled`` are ~0 s: the time
  shift was applied, exactly once), ``/timing/scheduled``, ``/timing/actual`` and ``/time``
  within 1 s of each other at every step (no column shifted alone); ``/scale/time`` and
  ``/bottle/time`` inside the steps' span (+-3 s); ``duration_s`` = the last step's time;
* ``manifest.json`` lists exactly the trial files, once each, and agrees on ``complete``;
  no ``.partial`` or temporary file is left, and ``lost+found`` holds no second name of a
  finished trial;
* checkpoints: ``best.pt`` and ``last.pt`` load with ``torch.load(weights_only=True)``,
  the sha256 of their weights (recomputed as ``agents/act/checkpoint.py:weights_id`` does)
  matches their ``checkpoint_id``; ``last.pt`` reaches the last step; no temporary file left.

Each point is **clean**, **inconsistent** (the check found a problem), **lost** (a trial
that was finished when the process died -- under its final name -- is gone or changed, or
the restart's own trial is missing; losing the trial that was being written is allowed)
or **blocked** (the next start refuses or fails).  The table: scenario, calls seen, crash
points, tried, clean, inconsistent, lost, blocked.  Exit 1 when any point is not clean,
2 when strace is missing or cannot inject.  docs/reliability.md holds the table as measured.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
SQUEEZELAB = [str(ROOT / ".venv" / "bin" / "squeezelab")] if (ROOT / ".venv" / "bin" / "squeezelab").exists() \
    else [sys.executable, "-m", "squeezelab"]
STRACE = shutil.which("strace") or "/usr/bin/strace"

#: The write-family system calls (the issue's seven and the variants libc and Python use).
SYSCALLS = ("write", "pwrite64", "writev", "pwritev", "pwritev2", "fsync", "fdatasync", "ftruncate",
            "rename", "renameat", "renameat2", "link", "linkat", "unlink", "unlinkat")
_FD_CALLS = {"write", "pwrite64", "writev", "pwritev", "pwritev2", "fsync", "fdatasync", "ftruncate"}

#: collect: short, small, and writing every 15 steps (so a kill mid-trial leaves steps to recover)
COLLECT_SETS = ["rig.camera.height=24", "rig.camera.width=32", "protocol.max_duration_s=4",
                "episodes.flush_every=15"]
#: the training data: 3 trials, the same camera
DATA_SETS = ["rig.camera.height=24", "rig.camera.width=32", "protocol.max_duration_s=12"]
#: a tiny ACT (as ACTConfig.tiny), a validation and a save every 2 steps
TRAIN_SETS = ["agents.act.dim_model=32", "agents.act.n_heads=2", "agents.act.dim_feedforward=64",
              "agents.act.n_encoder_layers=1", "agents.act.n_decoder_layers=1",
              "agents.act.n_vae_encoder_layers=1", "agents.act.latent_dim=4", "agents.act.batch_size=4",
              "agents.act.val_every=2", "agents.act.val_batches=1", "agents.act.save_every=2",
              "agents.act.dropout=0.0"]
TRAIN_STEPS = 4

_EPISODE = re.compile(r"^episode_(\d+)\.hdf5$")
_TRIAL_TEMP = re.compile(r"/\.episode_(\d+)\.hdf5\.[^/]+$")
_STREAMS = ("scale", "bottle")


def _sets(sets: list[str]) -> list[str]:
    out: list[str] = []
    for s in sets:
        out += ["--set", s]
    return out


# ---------------------------------------------------------------------------
# strace: the counting run's calls, and the point each one is
# ---------------------------------------------------------------------------


@dataclass
class Call:
    """One write-family call of a counting run."""

    index: int                  # 1-based, in the order strace saw them (all tracees)
    tid: int
    name: str
    paths: tuple[str, ...]      # fd paths (-y) and path arguments
    text: str
    match: tuple[str, ...] = ()  # those strace -P compares (6.1: only the first of rename's two)

    def short(self, root: str = "") -> str:
        p = ", ".join(_rel(x, root) for x in self.paths) or "?"
        return f"{self.name}({p})"


def _rel(p: str, root: str) -> str:
    if root and (p == root or p.startswith(root.rstrip("/") + "/")):
        return os.path.relpath(p, root)
    return p


_LINE = re.compile(r"^(\d+)\s+(\w+)\((.*)$")
_FD = re.compile(r"^(-?\d+|AT_FDCWD)(?:<([^>]*)>)?")
_STR = re.compile(r'"((?:[^"\\]|\\.)*)"')


def _unescape(s: str) -> str:
    return re.sub(r"\\(.)", r"\1", s)


def parse_strace(text: str) -> list[Call]:
    """The write-family calls of an ``strace -f -y -o`` log, in order (a call split by another
    thread's line is counted where it started)."""
    calls: list[Call] = []
    for line in text.splitlines():
        m = _LINE.match(line)
        if not m or m.group(2) not in SYSCALLS:
            continue
        tid, name, rest = int(m.group(1)), m.group(2), m.group(3)
        paths: list[str] = []
        if name in _FD_CALLS:
            fm = _FD.match(rest)
            if fm and fm.group(2):
                paths.append(fm.group(2))
        else:
            args = rest
            for fm in re.finditer(r"(?:^|, )(\d+)<([^>]*)>", args):       # dirfds of the *at calls
                paths.append(fm.group(2))
            paths += [_unescape(s) for s in _STR.findall(args)]
        match = tuple(paths[:1]) if name == "rename" else tuple(paths)
        calls.append(Call(len(calls) + 1, tid, name, tuple(paths), line[:200], match))
    return calls


@dataclass
class Point:
    """A crash point: the call it kills at, and how strace is told to."""

    scenario: str
    call: int                   # index of the call in the counting run
    name: str
    what: str                   # e.g. pwrite64(ds/.episode_0001.hdf5.partial)
    path: str | None            # -P PATH (stable path), or None: counted over all paths
    when: int                   # N: the N-th call of `name` (on `path`) of its thread
    reachable: bool = True
    shadow: str = ""            # why not reachable
    leftover: str = ""          # recovery: which leftover state it starts from


def _in_scope(c: Call, scope: str) -> bool:
    return any(p == scope or p.startswith(scope.rstrip("/") + "/") for p in c.paths)


def make_points(scenario: str, calls: list[Call], stable: set[str], scope: str, first: int, last: int,
                leftover: str = "") -> list[Point]:
    """One point per call in scope with ``first <= index <= last``."""
    points: list[Point] = []
    for c in calls:
        if not (first <= c.index <= last) or not _in_scope(c, scope):
            continue
        path = next((p for p in c.match if p in stable and p.startswith("/")), None)

        def counts(o: Call) -> bool:
            return o.name == c.name and (path is None or path in o.match)

        n = sum(1 for o in calls[:c.index] if o.tid == c.tid and counts(o))
        # Another tracee whose n-th such call comes first is killed there instead.
        seen: dict[int, int] = {}
        shadow = ""
        for o in calls[:c.index - 1]:
            if o.tid != c.tid and counts(o):
                seen[o.tid] = seen.get(o.tid, 0) + 1
                if seen[o.tid] == n:
                    shadow = f"thread {o.tid} makes its call {n} first: {o.short(scope)}"
                    break
        points.append(Point(scenario, c.index, c.name, c.short(scope), path, n, reachable=not shadow,
                            shadow=shadow, leftover=leftover))
    return points


def parse_calls(text: str | None) -> set[int] | None:
    """'5,40-60' -> {5, 40, ..., 60}; None: every call."""
    if not text:
        return None
    out: set[int] = set()
    for part in text.split(","):
        a, _, b = part.strip().partition("-")
        out.update(range(int(a), int(b or a) + 1))
    return out


def sample(points: list[Point], k: int | None) -> list[Point]:
    """``k`` evenly spaced points (the first and the last included), or all of them."""
    if k is None or k >= len(points):
        return list(points)
    if k <= 0:
        return []
    if k == 1:
        return [points[len(points) // 2]]
    idx = sorted({round(i * (len(points) - 1) / (k - 1)) for i in range(k)})
    return [points[i] for i in idx]


def strace_count(cmd: list[str], log: Path, cwd: Path, stdout: Path, timeout: float = 300) -> tuple[int, list[Call]]:
    """Run ``cmd`` under strace, recording every write-family call; returns (rc, calls)."""
    args = [STRACE, "-f", "--seccomp-bpf", "-qq", "-y", "-s", "48", "-e", "trace=" + ",".join(SYSCALLS),
            "-o", str(log), "--", *cmd]
    with open(stdout, "wb") as out:
        p = subprocess.run(args, cwd=cwd, stdout=out, stderr=subprocess.STDOUT, timeout=timeout, check=False)
    return p.returncode, parse_strace(log.read_text(errors="replace")) if log.exists() else []


@dataclass
class Kill:
    killed: bool
    rc: int
    hit: str
    seconds: float


def strace_kill(cmd: list[str], point: Point, log: Path, cwd: Path, stdout: Path, scope: str,
                timeout: float = 300) -> Kill:
    """Run ``cmd`` under strace, killed (SIGKILL) at ``point``."""
    # Not --seccomp-bpf: with it, strace 6.1 traces the calls but injects nothing.
    args = [STRACE, "-f", "-qq", "-y", "-s", "48", "-o", str(log), "-e", f"trace={point.name}"]
    if point.path:
        args += ["-P", point.path]
    args += ["-e", f"inject={point.name}:signal=KILL:when={point.when}", "--", *cmd]
    t0 = time.monotonic()
    with open(stdout, "wb") as out:
        try:
            p = subprocess.run(args, cwd=cwd, stdout=out, stderr=subprocess.STDOUT, timeout=timeout, check=False)
            rc = p.returncode
        except subprocess.TimeoutExpired:
            rc = 124
    secs = time.monotonic() - t0
    text = log.read_text(errors="replace") if log.exists() else ""
    killed = rc in (-9, 137)
    hit = ""
    if killed:
        lines = [ln for ln in text.splitlines() if _LINE.match(ln) and (ln.rstrip().endswith("= ?")
                                                                        or "<unfinished ...>" in ln)]
        got = parse_strace("\n".join(lines[-1:]))
        hit = got[0].short(scope) if got else "(the killed call was not logged)"
    return Kill(killed, rc, hit, secs)


def strace_ok() -> str:
    """'' when strace is here and can inject a SIGKILL; else why not."""
    if not Path(STRACE).exists():
        return "strace is not installed (apt-get install strace)"
    try:
        p = subprocess.run([STRACE, "-f", "-qq", "-o", os.devnull, "-e", "trace=write",
                            "-e", "inject=write:signal=KILL:when=1", "--", sys.executable, "-c",
                            "import os; os.write(1, b'x')"], capture_output=True, timeout=60, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"strace does not run here: {e}"
    if p.returncode not in (-9, 137):
        return f"strace cannot inject a SIGKILL here (rc {p.returncode}: {p.stderr.decode(errors='replace')[:120]})"
    return ""


# ---------------------------------------------------------------------------
# The independent reader
# ---------------------------------------------------------------------------


def sha256_file(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def trial_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    return sorted((p for p in folder.iterdir() if _EPISODE.match(p.name)), key=lambda p: int(_EPISODE.match(p.name)[1]))


def _leftovers(folder: Path) -> list[str]:
    """Hidden files of a finished output folder other than its lock: temporaries a run left."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") and not p.name.endswith(".lock"))


def check_trial(p: Path) -> tuple[list[str], dict[str, Any]]:
    """Problems of one trial file (h5py only), and what it holds."""
    import h5py
    import numpy as np

    probs: list[str] = []
    info: dict[str, Any] = {}
    try:
        f = h5py.File(p, "r", locking=False)
    except OSError as e:
        return [f"{p.name} does not open ({str(e).splitlines()[0][:80]})"], info
    with f:
        dsets: dict[str, Any] = {}
        f.visititems(lambda n, o: dsets.__setitem__(n, o) if isinstance(o, h5py.Dataset) else None)
        a = f.attrs
        info["complete"] = bool(a["complete"]) if "complete" in a else None
        info["stop_reason"] = a["stop_reason"].decode() if isinstance(a.get("stop_reason"), bytes) \
            else str(a.get("stop_reason"))
        if "complete" not in a:
            probs.append(f"{p.name}: no 'complete' attribute")
        if "time" not in dsets:
            return probs + [f"{p.name}: no /time"], info
        try:
            t = np.asarray(dsets["time"][...], dtype=np.float64)
        except (OSError, RuntimeError) as e:
            return probs + [f"{p.name}: /time does not read ({e})"], info
        T = len(t)
        info["steps"] = T
        for name, ds in dsets.items():
            if name.split("/")[0] in _STREAMS or ds.ndim == 0:
                continue
            if ds.shape[0] != T:
                probs.append(f"{p.name}: /{name} has {ds.shape[0]} rows for {T} steps")
        for group in _STREAMS:
            lens = {n: d.shape[0] for n, d in dsets.items() if n.split("/")[0] == group}
            if len(set(lens.values())) > 1:
                probs.append(f"{p.name}: /{group}/* lengths differ {lens}")
        if T == 0:
            return probs, info
        try:
            cols = {n: np.asarray(dsets[n][...], dtype=np.float64)
                    for n in ("timing/scheduled", "timing/actual", "phase") if n in dsets}
        except (OSError, RuntimeError) as e:
            return probs + [f"{p.name}: unreadable data ({e})"], info
        if not np.all(np.isfinite(t)):
            probs.append(f"{p.name}: /time holds non-finite values")
            return probs, info
        if np.any(np.diff(t) < -1e-9):
            probs.append(f"{p.name}: /time goes backwards")
        info["t0"], info["t1"] = float(t[0]), float(t[-1])
        sch = cols.get("timing/scheduled")
        for name in ("timing/scheduled", "timing/actual"):
            c = cols.get(name)
            if c is not None and len(c) == T:
                d = np.abs(c - t)
                if np.nanmax(d) > 1.0:
                    k = int(np.nanargmax(d))
                    probs.append(f"{p.name}: /{name} is {c[k] - t[k]:+.2f} s off /time at step {k} "
                                 f"(one column shifted, the other not)")
        ph = cols.get("phase")
        if ph is not None and len(ph) == T:
            reg = np.flatnonzero(ph == 1)
            if len(reg):
                r = int(reg[0])
                info["t_reg"] = float(t[r])
                if abs(t[r]) > 0.5:
                    probs.append(f"{p.name}: /time is {t[r]:+.2f} s at the first regulation step, not 0 "
                                 f"(time shift {'missing' if t[r] > 0 else 'applied twice'})")
                if sch is not None and len(sch) == T and abs(sch[r]) > 0.5:
                    probs.append(f"{p.name}: /timing/scheduled is {sch[r]:+.2f} s at the first regulation step, "
                                 f"not 0")
        lo, hi = float(t[0]) - 3.0, float(t[-1]) + 3.0
        for name in ("scale/time", "bottle/time"):
            if name in dsets and dsets[name].shape[0]:
                s = np.asarray(dsets[name][...], dtype=np.float64)
                if np.nanmin(s) < lo or np.nanmax(s) > hi:
                    probs.append(f"{p.name}: /{name} spans {np.nanmin(s):.2f}..{np.nanmax(s):.2f} s, the steps "
                                 f"{t[0]:.2f}..{t[-1]:.2f} s")
        if "duration_s" in a:
            dur = float(a["duration_s"])
            want = max(float(t[-1]), 0.0)
            if abs(dur - want) > 0.5:
                probs.append(f"{p.name}: duration_s {dur:.2f} s, the last step is at {t[-1]:.2f} s")
    return probs, info


def check_dataset(folder: Path) -> tuple[list[str], dict[str, Any]]:
    """Problems of a dataset folder (trial files, manifest, leftovers), and its trials."""
    probs: list[str] = []
    trials: dict[str, dict[str, Any]] = {}
    if not folder.is_dir():
        return ["the dataset folder is missing"], {"trials": trials}
    files = trial_files(folder)
    for p in files:
        pr, info = check_trial(p)
        probs += pr
        trials[p.name] = info
    left = _leftovers(folder)
    if left:
        probs.append("left behind: " + ", ".join(left))
    lf = folder / "lost+found"
    if lf.is_dir():
        inodes = {p.stat().st_ino: p.name for p in files}
        for q in lf.iterdir():
            try:
                ino = q.stat().st_ino
            except OSError:
                continue
            if ino in inodes:
                probs.append(f"lost+found/{q.name} is a second name of the finished {inodes[ino]}")
    mpath = folder / "manifest.json"
    if mpath.exists():
        try:
            m = json.loads(mpath.read_text(encoding="utf-8"))
            listed = [t.get("file") for t in m.get("trials", [])]
            for t in m.get("trials", []):
                info = trials.get(t.get("file"))
                if info is not None and info.get("complete") is not None \
                        and bool(t.get("complete")) != info["complete"]:
                    probs.append(f"manifest: {t.get('file')} complete={t.get('complete')}, the file says "
                                 f"{info['complete']}")
        except (OSError, ValueError, AttributeError) as e:
            probs.append(f"manifest.json unreadable ({str(e)[:80]})")
            listed = None
        if listed is not None:
            names = [p.name for p in files]
            extra = sorted(set(listed) - set(names))
            missing = sorted(set(names) - set(listed))
            dup = sorted({n for n in listed if listed.count(n) > 1})
            if extra or missing or dup:
                probs.append("manifest != files" + (f"; listed, no file: {extra}" if extra else "")
                             + (f"; not listed: {missing}" if missing else "") + (f"; twice: {dup}" if dup else ""))
    elif files:
        probs.append("no manifest.json")
    return probs, {"trials": trials}


_TORCH: Any = None


def _torch() -> Any:
    global _TORCH
    if _TORCH is None:
        import torch

        _TORCH = torch
    return _TORCH


def weights_sha256(weights: dict[str, Any]) -> str:
    """sha256 over the weights: per name (sorted) 'name:(shape):dtype' then the bytes, contiguous
    (as agents/act/checkpoint.py:weights_id computes it; reimplemented, not imported)."""
    torch = _torch()
    h = hashlib.sha256()
    for name in sorted(weights):
        t = weights[name].detach().cpu()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        if t.numel():
            h.update(t.clone(memory_format=torch.contiguous_format).reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def check_checkpoint(p: Path) -> tuple[str, dict[str, Any]]:
    """'' when ``p`` loads (weights only) and its weights match its id; else the problem."""
    torch = _torch()
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure is the finding
        return f"{p.name} does not load ({type(e).__name__}: {str(e).splitlines()[0][:80] if str(e) else ''})", {}
    try:
        meta = json.loads(payload["meta"])
        weights = payload["weights"]
        ident = str(meta["checkpoint_id"])
    except (KeyError, TypeError, ValueError) as e:
        return f"{p.name}: no meta/weights/checkpoint_id ({e})", {}
    digest = weights_sha256(weights)
    if not ident or not digest.startswith(ident):
        return f"{p.name}: the weights hash {digest[:12]} is not its checkpoint_id {ident}", meta
    return "", meta


def check_checkpoints(folder: Path, *, final_step: int | None) -> list[str]:
    probs: list[str] = []
    if not folder.is_dir():
        return ["the checkpoint folder is missing"] if final_step is not None else []
    for name in ("best.pt", "last.pt"):
        p = folder / name
        if not p.exists():
            if final_step is not None:
                probs.append(f"no {name}")
            continue
        why, meta = check_checkpoint(p)
        if why:
            probs.append(why)
        elif final_step is not None and name == "last.pt" and int(meta.get("step", -1)) != final_step:
            probs.append(f"last.pt is at step {meta.get('step')}, not {final_step}")
    left = _leftovers(folder)
    if left:
        probs.append("left behind: " + ", ".join(left))
    return probs


# ---------------------------------------------------------------------------
# Scenarios
# ---------------------------------------------------------------------------


@dataclass
class Result:
    scenario: str
    point: int
    what: str
    leftover: str
    killed: bool
    hit: str
    outcome: str                # clean | inconsistent | lost | blocked
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    demoted: bool = False       # a trial its writer had finished came back complete = False (allowed, noted)


@dataclass
class Summary:
    scenario: str
    calls: int = 0              # write-family calls the counting run saw (all paths)
    in_scope: int = 0           # ... of them touching the work folder: the crash points
    reachable: int = 0
    tried: int = 0
    not_reached: int = 0
    demoted: int = 0
    counts: dict[str, int] = field(default_factory=lambda: {"clean": 0, "inconsistent": 0, "lost": 0,
                                                            "blocked": 0})
    notes: list[str] = field(default_factory=list)


def _run(cmd: list[str], cwd: Path, log: Path, timeout: float = 300) -> tuple[int, str]:
    try:
        p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return 124, f"did not finish in {timeout:.0f} s"
    out = p.stdout + p.stderr
    log.write_text(out)
    return p.returncode, out


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    err = [ln for ln in lines if ln.lower().startswith(("error", "traceback")) or "error:" in ln.lower()]
    return (err[-1] if err else lines[-1] if lines else "")[:200]


def _fresh(src: Path, dst: Path) -> None:
    """``dst`` becomes a copy of ``src`` (the same absolute path every time: -P names it)."""
    if dst.exists():
        shutil.rmtree(dst)
    if src.exists():
        # cp -a, not shutil.copytree: a leftover of a kill between link and unlink is two names
        # of one file, and the copy must be too
        subprocess.run(["cp", "-a", str(src), str(dst)], check=True)
    else:
        dst.mkdir(parents=True)


def _trial_attrs(p: Path) -> dict[str, Any] | None:
    import h5py

    try:
        with h5py.File(p, "r", locking=False) as f:
            sr = f.attrs.get("stop_reason")
            return {"complete": bool(f.attrs.get("complete", False)),
                    "stop_reason": sr.decode() if isinstance(sr, bytes) else str(sr)}
    except (OSError, KeyError, ValueError):
        return None


def _finished_temporaries(ds: Path) -> list[str]:
    """Final names of the trials whose temporary already says complete (the writer had finished them)."""
    out = []
    if not ds.is_dir():
        return out
    for q in ds.iterdir():
        m = _TRIAL_TEMP.search("/" + q.name)
        if m:
            a = _trial_attrs(q)
            if a is not None and a["complete"] and a["stop_reason"] != "interrupted":
                out.append(f"episode_{int(m[1]):04d}.hdf5")
    return sorted(set(out))


def _snapshot(ds: Path) -> dict[str, str]:
    return {p.name: sha256_file(p) for p in trial_files(ds)}


class Sweep:
    def __init__(self, work: Path, k: int | None, verbose: bool = True,
                 leftovers: tuple[str, ...] = ("mid", "final", "link", "unlink"), calls: set[int] | None = None):
        self.work = work
        self.k = k
        self.only = calls
        self.verbose = verbose
        self.leftovers = leftovers
        self.results: list[Result] = []
        self.summaries: list[Summary] = []

    def pick(self, points: list[Point], k: int | None) -> list[Point]:
        """The points to try: the reachable ones (only those --calls names), ``k`` of them evenly spaced."""
        pts = [p for p in points if p.reachable and (self.only is None or p.call in self.only)]
        return sample(pts, k)

    def say(self, msg: str) -> None:
        if self.verbose:
            print(msg, file=sys.stderr, flush=True)

    # -- shared: the dataset runs ----------------------------------------------------------
    def _collect_cmd(self, ds: Path) -> list[str]:
        return [*SQUEEZELAB, "collect", "--agent", "pi", "--trials", "1", "--quiet", "--out", str(ds),
                *_sets(COLLECT_SETS)]

    def _dataset_point(self, scenario: str, pt: Point, base: Path, root: Path, leftover: str = "") -> Result:
        """Copy ``base`` to ROOT/run/ds, run the collect killed at ``pt``, start again, check."""
        area = root / "run"
        ds = area / "ds"
        self._fresh_area(base, area)
        before = _snapshot(ds)
        cmd = self._collect_cmd(ds)
        k = strace_kill(cmd, pt, root / "kill.strace", root, root / "cmd.out", str(area))
        after_kill = _snapshot(ds)
        left_at_kill = _leftovers(ds) if ds.is_dir() else []
        finished = _finished_temporaries(ds)
        res = Result(scenario, pt.call, pt.what, leftover, k.killed, k.hit, "clean", seconds=k.seconds)
        if not k.killed:
            res.notes.append(f"not reached (rc {k.rc})")
        t0 = time.monotonic()
        rc, out = _run(cmd, root, root / "restart.out")
        res.seconds += time.monotonic() - t0
        if rc != 0:
            res.outcome = "blocked"
            res.problems.append(f"the next start exits {rc}: {_last_line(out)}")
        if "Traceback" in out:
            res.problems.append("the next start printed a traceback")
        probs, _ = check_dataset(ds)
        res.problems += probs
        lost = []
        for name, digest in {**before, **after_kill}.items():
            now = ds / name
            if not now.exists():
                lost.append(f"{name} (finished before the kill) is gone")
            elif sha256_file(now) != digest:
                lost.append(f"{name} (finished before the kill) was changed")
        n_after = len(trial_files(ds))
        if rc == 0 and n_after < len(after_kill) + 1:
            lost.append(f"{n_after} trial file(s) after the next start, {len(after_kill)} before it: "
                        f"its own trial is missing")
        res.problems += lost
        if res.outcome != "blocked":
            res.outcome = "lost" if lost else ("inconsistent" if probs or "Traceback" in out else "clean")
        for name in finished:
            info = _trial_attrs(ds / name)
            if info is not None and not info.get("complete"):
                res.demoted = True
                res.notes.append(f"demoted: the writer had finished {name} (complete) when it was killed; "
                                 f"now complete={info.get('complete')}, stop_reason={info.get('stop_reason')}")
        if k.killed:
            res.notes.append(f"after the kill: {len(after_kill)} finished, temporaries: "
                             f"{', '.join(left_at_kill) or 'none'}")
        return res

    @staticmethod
    def _fresh_area(base: Path, area: Path) -> None:
        """ROOT/run holds only ``ds``, a copy of ``base`` (its lock beside it, if any, is gone)."""
        if area.exists():
            shutil.rmtree(area)
        area.mkdir(parents=True)
        _fresh(base, area / "ds")

    def _count_twice(self, cmd: list[str], prepare: Any, root: Path) -> tuple[list[Call], set[str]]:
        """Two counting runs (from the same starting state): the calls, and the paths both runs used."""
        runs = []
        for i in (1, 2):
            prepare()
            rc, calls = strace_count(cmd, root / f"count{i}.strace", root, root / "cmd.out")
            if rc != 0:
                raise RuntimeError(f"the counting run exits {rc}: {_last_line((root / 'cmd.out').read_text())}")
            runs.append(calls)
        p1 = {p for c in runs[0] for p in c.paths}
        p2 = {p for c in runs[1] for p in c.paths}
        if len(runs[0]) != len(runs[1]):
            self.say(f"  note: the counting runs saw {len(runs[0])} and {len(runs[1])} calls")
        return runs[0], p1 & p2

    # -- (a) collect -----------------------------------------------------------------------
    def setup_collect(self) -> tuple[Path, Path]:
        root = self.work / "collect"
        root.mkdir(parents=True, exist_ok=True)
        base = self.work / "base_collect"
        if not base.exists():
            rc, out = _run(self._collect_cmd(base), self.work, self.work / "base_collect.out")
            if rc != 0:
                raise RuntimeError(f"the first trial could not be collected: {_last_line(out)}")
            for q in self.work.glob(".base_collect*.lock"):
                q.unlink()
        return root, base

    def collect_points(self) -> tuple[list[Point], Summary]:
        root, base = self.setup_collect()
        area = root / "run"
        calls, stable = self._count_twice(self._collect_cmd(area / "ds"), lambda: self._fresh_area(base, area), root)
        points = make_points("collect", calls, stable, str(area), 1, len(calls))
        s = Summary("collect", calls=len(calls), in_scope=len(points), reachable=sum(p.reachable for p in points))
        self._calls_collect = calls
        return points, s

    def run_collect(self) -> Summary:
        self.say("collect: counting ...")
        points, s = self.collect_points()
        root, base = self.setup_collect()
        todo = self.pick(points, self.k)
        self.say(f"collect: {s.calls} calls, {s.in_scope} in the work folder, {s.reachable} reachable; "
                 f"trying {len(todo)}")
        for pt in todo:
            self._record(s, self._dataset_point("collect", pt, base, root))
        self.summaries.append(s)
        return s

    # -- (b) recovery ----------------------------------------------------------------------
    @staticmethod
    def _leftover_point(name: str, points: list[Point], calls: list[Call]) -> Point | None:
        """The collect's crash point that leaves the leftover ``name``: mid (half-way through the
        trial's writes), final (the last write before the trial is published: the writer's
        final close), link (the publish itself), unlink (just after it)."""
        by_call = {c.index: c for c in calls}

        def temp(p: Point) -> bool:          # a call on the trial's own temporary file(s)
            return any(_TRIAL_TEMP.search(x) for x in by_call[p.call].paths)

        def final(p: Point) -> bool:         # ... that names the trial's final file
            return any(re.search(r"/episode_\d+\.hdf5$", x) for x in by_call[p.call].paths)

        writes = [p for p in points if p.reachable and temp(p) and p.name in ("pwrite64", "write", "pwritev")]
        publish = next((p for p in points if p.reachable and final(p)
                        and p.name in ("link", "linkat", "rename", "renameat", "renameat2")), None)
        if name == "mid":
            return writes[len(writes) // 2] if writes else None
        if name == "final":
            before = [p for p in writes if publish is None or p.call < publish.call]
            return before[-1] if before else None
        if name == "link":
            return publish
        if name == "unlink":
            return next((p for p in points if p.reachable and publish is not None and p.call > publish.call
                         and temp(p)), None)
        raise ValueError(f"unknown leftover {name!r} (mid, final, link, unlink)")

    def run_recovery(self) -> Summary:
        s = Summary("recovery")
        self.say("recovery: counting the collect to place its leftovers ...")
        cpoints, _ = self.collect_points()
        ccalls = self._calls_collect
        croot, cbase = self.setup_collect()
        root = self.work / "recovery"
        root.mkdir(parents=True, exist_ok=True)
        area = root / "run"
        ds = area / "ds"
        per = None if self.k is None else max(1, math.ceil(self.k / max(1, len(self.leftovers))))
        for name in self.leftovers:
            lp = self._leftover_point(name, cpoints, ccalls)
            if lp is None:
                s.notes.append(f"leftover {name}: no such call in the collect")
                continue
            # The leftover: the collect killed at that point (in the collect's own folder, then copied).
            carea = croot / "run"
            self._fresh_area(cbase, carea)
            k = strace_kill(self._collect_cmd(carea / "ds"), lp, croot / "left.strace", croot, croot / "cmd.out",
                            str(carea))
            temps = sorted(q.name for q in (carea / "ds").iterdir() if _TRIAL_TEMP.search("/" + q.name))
            if not k.killed or not temps:
                s.notes.append(f"leftover {name}: the kill at {lp.what} #{lp.when} left no trial temporary "
                               f"(killed={k.killed})")
                continue
            base = self.work / f"base_recovery_{name}"
            _fresh(carea / "ds", base)
            s.notes.append(f"leftover {name}: killed at {k.hit} (collect call {lp.call}), left {', '.join(temps)}")
            calls, stable = self._count_twice(self._collect_cmd(ds), lambda: self._fresh_area(base, area), root)
            # The recovery: the calls before the first one on the new trial's files.
            seen = [int(m[1]) for q in base.iterdir()
                    if (m := re.match(r"^\.?episode_(\d+)\.hdf5", q.name))]
            new = f"episode_{max(seen, default=-1) + 1:04d}.hdf5"
            cut = next((c.index for c in calls if any(os.path.basename(p).lstrip(".").startswith(new)
                                                      for p in c.paths)), len(calls) + 1)
            points = make_points("recovery", calls, stable, str(area), 1, cut - 1, leftover=name)
            s.calls += len(calls)
            s.in_scope += len(points)
            s.reachable += sum(p.reachable for p in points)
            todo = self.pick(points, per)
            self.say(f"recovery ({name}): {len(calls)} calls, {cut - 1} before the new trial, {len(points)} in the "
                     f"work folder; trying {len(todo)}")
            for pt in todo:
                self._record(s, self._dataset_point("recovery", pt, base, root, leftover=name))
        self.summaries.append(s)
        return s

    # -- (c) checkpoint --------------------------------------------------------------------
    def _train_cmd(self, data: Path, ck: Path, resume: bool = False) -> list[str]:
        if resume:
            return [*SQUEEZELAB, "train", str(data), "--out", str(ck), "--resume", "--steps", str(TRAIN_STEPS),
                    "--quiet"]
        return [*SQUEEZELAB, "train", str(data), "--out", str(ck), "--steps", str(TRAIN_STEPS), "--quiet",
                *_sets(TRAIN_SETS)]

    def run_checkpoint(self) -> Summary:
        s = Summary("checkpoint")
        root = self.work / "checkpoint"
        root.mkdir(parents=True, exist_ok=True)
        area = root / "run"
        data = self.work / "train_data"
        if not data.exists():
            rc, out = _run([*SQUEEZELAB, "collect", "--agent", "pi", "--trials", "3", "--quiet", "--out", str(data),
                            *_sets(DATA_SETS)], self.work, self.work / "train_data.out")
            if rc != 0:
                raise RuntimeError(f"the training data could not be collected: {_last_line(out)}")
        ck = area / "ck"

        def clean() -> None:
            if area.exists():
                shutil.rmtree(area)
            area.mkdir(parents=True)

        self.say("checkpoint: counting ...")
        calls, stable = self._count_twice(self._train_cmd(data, ck), clean, root)
        # The first saves: up to the first publish of best.pt and of last.pt, and one call after
        # (the folder's fsync).
        firsts = [next((c.index for c in calls if str(ck / n) in c.paths), None) for n in ("best.pt", "last.pt")]
        last = (max(i for i in firsts if i is not None) + 1) if any(i is not None for i in firsts) else len(calls)
        points = make_points("checkpoint", calls, stable, str(area), 1, last)
        s.calls, s.in_scope, s.reachable = len(calls), len(points), sum(p.reachable for p in points)
        todo = self.pick(points, self.k)
        self.say(f"checkpoint: {len(calls)} calls, {len(points)} in the first saves; trying {len(todo)}")
        for pt in todo:
            clean()
            k = strace_kill(self._train_cmd(data, ck), pt, root / "kill.strace", root, root / "cmd.out", str(area))
            res = Result("checkpoint", pt.call, pt.what, "", k.killed, k.hit, "clean", seconds=k.seconds)
            if not k.killed:
                res.notes.append(f"not reached (rc {k.rc})")
            probs = check_checkpoints(ck, final_step=None)
            probs = [q for q in probs if not q.startswith("left behind")]      # the restart cleans up
            had = [n for n in ("best.pt", "last.pt") if (ck / n).exists()]
            resume = bool(had)
            res.notes.append(f"after the kill: {', '.join(had) or 'no checkpoint'}; restart "
                             f"{'with --resume' if resume else 'the same command'}")
            t0 = time.monotonic()
            rc, out = _run(self._train_cmd(data, ck, resume=resume), root, root / "restart.out")
            res.seconds += time.monotonic() - t0
            if rc != 0:
                res.outcome = "blocked"
                res.problems.append(f"the restart exits {rc}: {_last_line(out)}")
            probs += check_checkpoints(ck, final_step=TRAIN_STEPS if rc == 0 else None)
            res.problems += probs
            if res.outcome != "blocked" and probs:
                res.outcome = "inconsistent"
            self._record(s, res)
        self.summaries.append(s)
        return s

    # ------------------------------------------------------------------------------------
    def _record(self, s: Summary, r: Result) -> None:
        s.tried += 1
        s.not_reached += 0 if r.killed else 1
        s.demoted += int(r.demoted)
        s.counts[r.outcome] += 1
        self.results.append(r)
        self.say(f"  {r.scenario} call {r.point} {r.what}{' [' + r.leftover + ']' if r.leftover else ''}: "
                 f"{r.outcome}" + (f" -- {'; '.join(r.problems)[:300]}" if r.problems else "")
                 + (f" ({r.hit})" if r.killed and r.hit != r.what else "") + f" {r.seconds:.1f} s")


def table(summaries: list[Summary]) -> str:
    head = ["scenario", "calls seen", "crash points", "tried", "clean", "inconsistent", "lost", "blocked"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summaries:
        pts = f"{s.in_scope}" + (f" ({s.in_scope - s.reachable} not reachable alone)" if s.in_scope != s.reachable
                                 else "")
        tried = f"{s.tried}" + (f" ({s.not_reached} not reached)" if s.not_reached else "")
        lines.append("| " + " | ".join([s.scenario, str(s.calls), pts, tried, str(s.counts["clean"]),
                                        str(s.counts["inconsistent"]), str(s.counts["lost"]),
                                        str(s.counts["blocked"])]) + " |")
    return "\n".join(lines)


SCENARIOS = ("collect", "recovery", "checkpoint")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default=",".join(SCENARIOS), help="comma-separated: " + ", ".join(SCENARIOS))
    ap.add_argument("--sample", type=int, metavar="K", help="K evenly spaced crash points per scenario (default: all)")
    ap.add_argument("--leftovers", default="mid,final,link,unlink",
                    help="recovery: the leftover states it starts from (mid, final, link, unlink)")
    ap.add_argument("--calls", help="only these calls of the counting run, e.g. 5,200-230 (to rerun a point)")
    ap.add_argument("--json", type=Path, help="write the summaries and every point here")
    ap.add_argument("--keep", type=Path, help="work folder to keep (default: a temporary one, removed)")
    ap.add_argument("--quiet", action="store_true", help="no line per point")
    ap.add_argument("--squeezelab", metavar="CMD",
                    help="the command to sweep (default: .venv/bin/squeezelab), e.g. to sweep another tree: "
                         "'env PYTHONPATH=/old/tree .venv/bin/python -m squeezelab'")
    a = ap.parse_args(argv)
    if a.squeezelab:
        import shlex

        SQUEEZELAB[:] = shlex.split(a.squeezelab)
    names = [n.strip() for n in a.scenario.split(",") if n.strip()]
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        ap.error(f"unknown scenario(s) {', '.join(unknown)} (known: {', '.join(SCENARIOS)})")
    why = strace_ok()
    if why:
        print(f"crashpoints: {why}", file=sys.stderr)
        return 2
    work = a.keep.resolve() if a.keep else Path(tempfile.mkdtemp(prefix="squeezelab-crash-"))
    work.mkdir(parents=True, exist_ok=True)
    sweep = Sweep(work, a.sample, verbose=not a.quiet,
                  leftovers=tuple(x.strip() for x in a.leftovers.split(",") if x.strip()), calls=parse_calls(a.calls))
    t0 = time.monotonic()
    failed: list[str] = []
    try:
        for n in names:
            try:
                getattr(sweep, f"run_{n}")()
            except (RuntimeError, OSError, subprocess.SubprocessError) as e:
                failed.append(f"{n}: {e}")
                print(f"crashpoints: {n}: {e}", file=sys.stderr)
    finally:
        if a.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    wall = time.monotonic() - t0
    for s in sweep.summaries:
        print(f"{s.scenario}: saw {s.calls} write-family calls; {s.in_scope} crash points, {s.reachable} reachable "
              f"by strace's per-thread counting; tried {s.tried}" + (f" ({s.not_reached} not reached)"
                                                                       if s.not_reached else "")
              + (f"; {s.demoted} finished trial(s) came back complete = False" if s.demoted else ""))
        for n in s.notes:
            print(f"  {n}")
    print(table(sweep.summaries))
    bad = [r for r in sweep.results if r.outcome != "clean"]
    for r in bad:
        print(f"- {r.scenario}{' [' + r.leftover + ']' if r.leftover else ''} call {r.point} {r.what}"
              f"{' (killed at ' + r.hit + ')' if r.killed and r.hit and r.hit != r.what else ''}: {r.outcome}: "
              + "; ".join(r.problems))
    print(f"({wall:.0f} s)")
    if a.json:
        a.json.write_text(json.dumps({"summaries": [asdict(s) for s in sweep.summaries],
                                      "points": [asdict(r) for r in sweep.results], "errors": failed,
                                      "seconds": wall}, indent=1))
    return 1 if bad or failed else 0


if __name__ == "__main__":
    sys.exit(main())
