"""One output discipline for every command that writes: locked, written aside, published.

Every command's output (a dataset folder, an export, a checkpoint folder, a plot, an
``.rrd`` file, a tuned preset) goes through this module:

* **locked for the whole run** -- :func:`lock_output` takes an exclusive ``flock`` on
  ``PARENT/.NAME.lock`` (beside the target, so it exists before the target does).  A
  second writer gets :class:`OutputBusy` (exit 2) naming the holder's pid and command.
  The kernel drops the lock when the process dies, even under SIGKILL.  A dataset folder
  (``collect``, ``eval``) also keeps its own ``DIR/.lock`` (:mod:`squeezelab.dataset`);
  replacing a folder (``--overwrite``) takes that lock too, so a run writing into it is
  never replaced under it.
* **written under a temporary name beside its final place** and **published without
  replacing anything**: :func:`publish_folder` and :func:`publish_file` yield a hidden
  temporary (``.NAME.<random>.partial``) and put it under the final name only when the
  block ends without an error, with ``renameat2(RENAME_NOREPLACE)`` (a folder) or
  ``link`` (a file): whatever appeared at the final name meanwhile is never replaced.
  A failed run leaves nothing under the final name, and its temporary is removed (or, if
  the process was killed, removed by the next run that takes the same lock).
* an existing artefact is **replaced only with ``overwrite``**, never while its own lock
  is held, and **never an input**: an output equal to, inside, or around one of the
  command's inputs is refused (:class:`OutputRefused`, exit 2).
* **file-system errors become one line** naming the path (:class:`OutputWriteError`,
  exit 1): ``no space left on device``, ``read-only file system``, ``permission denied``.
* temporary folders take the user's umask (``mkdtemp`` alone would make them 0700).

Recovery is idempotent: a run killed between moving an old artefact aside
(``.NAME.old-<pid>``) and publishing the new one leaves the old one aside; the next run
under the same lock puts it back before it does anything else.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import fcntl
import re
import os
import shutil
import socket
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

__all__ = [
    "OutputBusy", "OutputRefused", "OutputWriteError", "OutputLock", "lock_output", "lock_file_for",
    "check_not_input", "publish_folder", "publish_file", "describe_oserror", "write_error", "umask",
    "make_dir", "rename_noreplace", "atomic_write_text", "atomic_write_bytes", "fsync_path", "redirect_to_devnull",
]


class OutputBusy(RuntimeError):
    """Another run holds the output's lock (exit 2); the message names the output and the holder."""


class OutputRefused(ValueError):
    """The output cannot be written as asked (exit 2): it exists, it is an input, it is a file."""


class OutputWriteError(RuntimeError):
    """The file system refused a write (exit 1); one line naming the path and the reason."""


# ---------------------------------------------------------------------------
# Errors in one line
# ---------------------------------------------------------------------------

_REASONS = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EIO: "input/output error",
    errno.ENOTDIR: "a path component is not a folder",
    errno.EISDIR: "is a folder",
    errno.ENAMETOOLONG: "file name too long",
}


def describe_oserror(e: BaseException) -> str:
    """A short reason for an I/O failure, from its errno or (HDF5, PyAV, torch) its text."""
    if isinstance(e, OSError) and e.errno in _REASONS:
        return _REASONS[e.errno]
    text = str(e)
    low = text.lower()
    for key, msg in (("no space", _REASONS[errno.ENOSPC]), ("errno = 28", _REASONS[errno.ENOSPC]),
                     ("errno 28", _REASONS[errno.ENOSPC]), ("read-only", _REASONS[errno.EROFS]),
                     ("errno = 30", _REASONS[errno.EROFS]), ("errno 30", _REASONS[errno.EROFS]),
                     ("permission denied", _REASONS[errno.EACCES]), ("errno = 13", _REASONS[errno.EACCES]),
                     ("errno 13", _REASONS[errno.EACCES]), ("errno = 5,", _REASONS[errno.EIO])):
        if key in low:
            return msg
    if isinstance(e, OSError) and e.strerror:
        return e.strerror.lower()
    first = text.splitlines()[0] if text else type(e).__name__
    return first[:160]


def write_error(path: str | Path, e: BaseException, what: str = "could not write") -> OutputWriteError:
    """The one-line error for a failed write of ``path``."""
    return OutputWriteError(f"{path}: {what} ({describe_oserror(e)})")


def umask() -> int:
    """The process's umask (read without changing it where /proc has it)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    m = os.umask(0o022)
    os.umask(m)
    return m


def make_dir(path: str | Path) -> Path:
    """``mkdir -p`` with a one-line error (:class:`OutputWriteError`, :class:`OutputRefused` for a file)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputRefused(f"{path} is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputRefused(f"{path}: a path component is a file, not a folder") from None
    except OSError as e:
        raise write_error(path, e, "cannot create the folder") from None
    return path


# ---------------------------------------------------------------------------
# Locks
# ---------------------------------------------------------------------------


def lock_file_for(target: str | Path) -> Path:
    """The lock file of an output: ``PARENT/.NAME.lock`` (it exists before the output does)."""
    target = Path(target)
    return target.parent / f".{target.name}.lock"


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 400, 0).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return text or "holder unknown"


def _describe_self(command: str | None) -> str:
    from squeezelab.clock import utc_timestamp

    if command is None:
        command = " ".join(Path(sys.argv[0]).name if i == 0 else a for i, a in enumerate(sys.argv))[:200]
    info = f"pid {os.getpid()} on {socket.gethostname()}, since {utc_timestamp()}"
    return info + (f", {command}" if command else "")


@dataclass
class OutputLock:
    """An exclusive lock on one lock file, held until :meth:`release` (or the process ends)."""

    path: Path
    target: Path
    fd: int | None = None

    def acquire(self, command: str | None = None, *, what: str = "squeezelab run") -> "OutputLock":
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except FileExistsError:
            raise OutputRefused(f"{self.target}: a path component is a file, not a folder") from None
        except OSError as e:
            raise write_error(self.target, e, "cannot lock") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                os.close(fd)
                raise write_error(self.target, e, "cannot lock") from None
            holder = _holder(fd)
            os.close(fd)
            raise OutputBusy(f"{self.target} is being written by another {what} ({holder}): "
                             f"wait for it to finish or choose another output") from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, (_describe_self(command) + "\n").encode(), 0)
        except OSError:
            pass                       # the lock holds; only the holder's description is missing
        self.fd = fd
        return self

    def release(self) -> None:
        """Release the lock (the lock file stays: removing it would race a waiting writer)."""
        if self.fd is not None:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
            finally:
                os.close(self.fd)
                self.fd = None

    @property
    def held(self) -> bool:
        return self.fd is not None

    def __enter__(self) -> "OutputLock":
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def lock_output(target: str | Path, command: str | None = None, *, lock_path: str | Path | None = None,
                what: str = "squeezelab run") -> OutputLock:
    """Lock ``target`` for this process (``PARENT/.NAME.lock``, or ``lock_path``); raises
    :class:`OutputBusy` naming the holder when another process has it."""
    target = Path(target)
    path = Path(lock_path) if lock_path is not None else lock_file_for(target)
    return OutputLock(path, target).acquire(command, what=what)


def try_lock_inner(folder: Path, name: str = ".lock", command: str | None = None) -> OutputLock | None:
    """Take a folder's own lock (a dataset's ``DIR/.lock``) when it has one, else None."""
    p = folder / name
    if not p.exists():
        return None
    return OutputLock(p, folder).acquire(command)


# ---------------------------------------------------------------------------
# Inputs and outputs
# ---------------------------------------------------------------------------


def _real(p: str | Path) -> Path:
    return Path(os.path.realpath(os.path.abspath(p)))


def check_not_input(out: str | Path, inputs: Iterable[str | Path], flag: str = "--out") -> None:
    """Refuse an output equal to, inside, or containing one of the inputs (:class:`OutputRefused`)."""
    o = _real(out)
    for i in inputs:
        r = _real(i)
        if o == r:
            raise OutputRefused(f"{flag} {out} is one of the inputs; give another {flag}")
        if r in o.parents:
            raise OutputRefused(f"{flag} {out} is inside the input {i}; give a folder outside it")
        if o in r.parents:
            raise OutputRefused(f"{flag} {out} contains the input {i}; replacing it would delete that input")


# ---------------------------------------------------------------------------
# Publishing
# ---------------------------------------------------------------------------

_RENAME_NOREPLACE = 1
_AT_FDCWD = -100
_libc = None


def _renameat2():
    global _libc
    if _libc is None:
        try:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        except OSError:
            _libc = False
    fn = getattr(_libc, "renameat2", None) if _libc else None
    return fn


def rename_noreplace(src: str | Path, dst: str | Path) -> None:
    """Rename ``src`` to ``dst``, failing with FileExistsError when ``dst`` exists (a file or
    a folder, even an empty one).  ``renameat2(RENAME_NOREPLACE)`` where the kernel and file
    system have it; otherwise ``link`` + ``unlink`` for a file, and for a folder a check and
    ``rename`` (``rename`` never replaces a non-empty folder)."""
    s, d = os.fsencode(str(src)), os.fsencode(str(dst))
    fn = _renameat2()
    if fn is not None:
        if fn(_AT_FDCWD, s, _AT_FDCWD, d, _RENAME_NOREPLACE) == 0:
            return
        err = ctypes.get_errno()
        if err == errno.EEXIST:
            raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(dst))
        if err not in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
            raise OSError(err, os.strerror(err), str(src))
    if os.path.isdir(src):
        if os.path.lexists(dst):
            raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(dst))
        os.rename(src, dst)
    else:
        os.link(src, dst)
        os.unlink(src)


def fsync_path(p: str | Path) -> None:
    """fsync a file or a folder by its path, best effort (a rename's durability: its folder)."""
    with contextlib.suppress(OSError):
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


_fsync_path = fsync_path


def redirect_to_devnull(fd: int | None) -> None:
    """Point descriptor ``fd`` at /dev/null, best effort: whatever is still written through it
    (HDF5's last writes to a full disk, a console's to a closed terminal) is dropped."""
    if fd is None:
        return
    try:
        null = os.open(os.devnull, os.O_RDWR)
    except OSError:
        return
    try:
        os.dup2(null, fd)
    except OSError:
        pass
    finally:
        os.close(null)


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            _fsync_path(Path(dirpath) / name)
    _fsync_path(root)


def _old_name(out: Path) -> Path:
    return out.with_name(f".{out.name}.old-{os.getpid()}")


def _clean_leftovers(out: Path) -> list[str]:
    """Under the output's lock: what a killed run left beside ``out`` (its temporary, an old
    artefact moved aside) is cleaned -- an old one is put back when ``out`` is missing."""
    notes: list[str] = []
    parent = out.parent
    if not parent.is_dir():
        return notes
    name = re.escape(out.name)
    old_re = re.compile(rf"^\.{name}\.old-\d+$")
    tmp_re = re.compile(rf"^\.{name}\.tmp-[A-Za-z0-9_]{{8}}\.partial(\.[^.]*)?$")
    entries = sorted(parent.iterdir())
    for old in (p for p in entries if old_re.match(p.name)):
        if not os.path.lexists(out):
            try:
                rename_noreplace(old, out)
                notes.append(f"{out}: put back the previous version a killed run had moved aside")
                continue
            except OSError:
                pass
        _remove(old)
    for tmp in (p for p in entries if tmp_re.match(p.name)):
        _remove(tmp)
        notes.append(f"{out}: removed {tmp.name}, left by a run that died")
    return notes


def _remove(p: Path) -> None:
    with contextlib.suppress(OSError):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink()


def _prepare(out: Path, overwrite: bool, inputs: Iterable[str | Path], kind: str, flag: str,
             overwrite_flag: str | None = "--overwrite") -> None:
    check_not_input(out, inputs, flag)
    if os.path.lexists(out):
        if kind == "folder" and not out.is_dir():
            raise OutputRefused(f"{flag} {out} is a file; give a folder")
        if kind == "file" and out.is_dir():
            raise OutputRefused(f"{flag} {out} is a folder; give a file name")
        if kind == "folder" and out.is_dir() and not any(out.iterdir()):
            return                      # an empty folder is taken (it is replaced at the end)
        if not overwrite:
            hint = f" (or {overwrite_flag} to replace it)" if overwrite_flag else ""
            raise OutputRefused(f"{out} exists; give a new {flag}{hint}")


@contextlib.contextmanager
def publish_folder(out: str | Path, *, overwrite: bool = False, inputs: Iterable[str | Path] = (),
                   command: str | None = None, flag: str = "--out",
                   notes: list[str] | None = None, overwrite_flag: str | None = "--overwrite") -> Iterator[Path]:
    """Lock ``out``, yield a fresh temporary folder beside it, and publish it as ``out`` when
    the block ends without an error.  ``out`` must not exist (an empty folder is taken)
    unless ``overwrite``; then the old one is replaced at the end, after taking its own
    ``.lock`` if it is a dataset folder (a run writing into it makes this :class:`OutputBusy`).
    Raises :class:`OutputRefused`, :class:`OutputBusy`, :class:`OutputWriteError`."""
    out = Path(out)
    inputs = list(inputs)
    _prepare(out, overwrite, inputs, "folder", flag, overwrite_flag)
    make_dir(out.parent)
    with lock_output(out, command) as _lock:
        left = _clean_leftovers(out)
        if notes is not None:
            notes.extend(left)
        _prepare(out, overwrite, inputs, "folder", flag, overwrite_flag)       # again, under the lock
        inner = try_lock_inner(out) if out.is_dir() else None
        try:
            try:
                tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", suffix=".partial", dir=out.parent))
                os.chmod(tmp, 0o777 & ~umask())
            except OSError as e:
                raise write_error(out.parent, e, "cannot create a folder in") from None
            try:
                yield tmp
                _fsync_tree(tmp)
                _publish(tmp, out, overwrite)
            except BaseException:
                _remove(tmp)
                raise
        finally:
            if inner is not None:
                inner.release()


@contextlib.contextmanager
def publish_file(out: str | Path, *, overwrite: bool = False, inputs: Iterable[str | Path] = (),
                 command: str | None = None, flag: str = "--out",
                 notes: list[str] | None = None, overwrite_flag: str | None = "--overwrite") -> Iterator[Path]:
    """As :func:`publish_folder`, for one file: yields a temporary path (not created) beside
    ``out`` with the same suffix, published as ``out`` at the end."""
    out = Path(out)
    inputs = list(inputs)
    _prepare(out, overwrite, inputs, "file", flag, overwrite_flag)
    make_dir(out.parent)
    with lock_output(out, command):
        left = _clean_leftovers(out)
        if notes is not None:
            notes.extend(left)
        _prepare(out, overwrite, inputs, "file", flag, overwrite_flag)
        try:
            fd, name = tempfile.mkstemp(prefix=f".{out.name}.tmp-", suffix=".partial" + out.suffix, dir=out.parent)
            os.close(fd)
            os.chmod(name, 0o666 & ~umask())
        except OSError as e:
            raise write_error(out.parent, e, "cannot create a file in") from None
        tmp = Path(name)
        # the ".partial<suffix>" ending lets tools that pick a format by suffix (matplotlib) work
        try:
            yield tmp
            _fsync_path(tmp)
            _publish(tmp, out, overwrite)
        except BaseException:
            _remove(tmp)
            raise


def _publish(tmp: Path, out: Path, overwrite: bool) -> None:
    try:
        if out.is_dir() and not out.is_symlink() and not any(out.iterdir()):
            out.rmdir()                                   # an empty folder was taken
        if os.path.lexists(out):
            if not overwrite:
                raise OutputRefused(f"{out} appeared while this run wrote it; not replaced "
                                    f"(give a new --out, or --overwrite)")
            if tmp.is_dir():
                old = _old_name(out)
                os.rename(out, old)
                try:
                    rename_noreplace(tmp, out)
                except BaseException:
                    with contextlib.suppress(OSError):
                        rename_noreplace(old, out)
                    raise
                _remove(old)
            else:
                os.replace(tmp, out)                          # one file: replaced atomically
        else:
            rename_noreplace(tmp, out)
        _fsync_path(out.parent)
    except FileExistsError:
        raise OutputRefused(f"{out} appeared while this run wrote it; not replaced") from None
    except OutputRefused:
        raise
    except OSError as e:
        raise write_error(out, e, "could not publish") from None


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``path`` whole or not at all (temporary beside it, fsync, rename over it).  For a
    command's own state files (``study.json``), written only under the command's lock."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise write_error(path, e) from None


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))
