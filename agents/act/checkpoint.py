"""ACT checkpoints: plain tensors plus JSON metadata, safe to read with ``weights_only=True``.

A checkpoint file is ``torch.save`` of a dict holding only tensors, strings
and numbers::

    {"format": "squeezelab-act", "format_version": 1,
     "meta": "<JSON text>",                    # everything descriptive, see below
     "weights": {name: tensor},                # the model's state dict (incl. normalisation)
     "optimizer": {...},                       # last.pt only: AdamW state (tensors, numbers)
     "rng": {"torch": uint8 tensor}}           # last.pt only: torch's RNG state

``meta`` records the config (ACTConfig), the model spec, the normalisation
statistics, the observation spec (image size, state names), the datasets
(``squeezelab.episodes.dataset_id``) and the agent that made them
(``trained_on``), the step and losses, the software version, the sampler
state, and ``checkpoint_id`` -- a hash of the weights, written into every
trial an evaluation produces -- and, in ``last.pt``, ``state_id``, a hash of
the optimiser and RNG state.  No class is ever pickled, so loading cannot
run code: files are read with ``torch.load(weights_only=True)`` only.

Loading checks both hashes: PyTorch does not verify the zip members'
CRC-32 when it reads tensors, so a file damaged in place (a few KB
overwritten by a bad disk or a broken copy) would otherwise load, and an
evaluation would run NaN weights and record a ``checkpoint_id`` they no
longer have.  The recomputed hash must equal the recorded one, or the
file is refused in one line ("damaged checkpoint").  The cost is one
SHA-256 pass over the tensors, read in place (no copy): 0.14 s of CPU time
for the 206 MB best.pt of the default model on an AMD EPYC (Zen 4) core
(about 1.5 GB/s), beside 0.1-0.7 s for ``torch.load`` itself.

Writes are atomic: a temporary file (``.NAME.<pid>.tmp``) in the same
folder, flushed to disk, then renamed over the target; a failed write
(full disk, read-only folder) removes its temporary and raises one line
naming the path (:class:`squeezelab.outputs.OutputWriteError`).  The
temporaries of a save killed outright are removed by the next training
that takes the folder's lock (:func:`remove_temporaries`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from squeezelab.agents.act._torch import torch
from squeezelab.outputs import fsync_path, make_dir, write_error

FORMAT = "squeezelab-act"
FORMAT_VERSION = 1
BEST = "best.pt"
LAST = "last.pt"

REQUIRED_META = ("config", "model_spec", "stats", "observation", "datasets", "trained_on", "step",
                 "software_version", "checkpoint_id")


class CheckpointError(ValueError):
    """An unreadable or foreign checkpoint; one line naming the path and the reason."""


@dataclass
class Checkpoint:
    path: Path
    meta: dict[str, Any]
    weights: dict[str, torch.Tensor]
    optimizer: dict[str, Any] | None = None
    rng: dict[str, Any] = field(default_factory=dict)

    @property
    def checkpoint_id(self) -> str:
        return str(self.meta["checkpoint_id"])


def _tensor_bytes(t: torch.Tensor) -> Any:
    """The tensor's bytes in C order, as a buffer (no copy when the tensor is already contiguous)."""
    t = t.detach().cpu()
    # reshape(-1) gives unit stride whatever the memory format (channels-last weights)
    return t.contiguous(memory_format=torch.contiguous_format).reshape(-1).view(torch.uint8).numpy()


def weights_id(weights: dict[str, torch.Tensor]) -> str:
    """A short hash of the weights (names, shapes, dtypes and bytes), stable across saves."""
    h = hashlib.sha256()
    for name in sorted(weights):
        t = weights[name]
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        if t.numel():
            h.update(_tensor_bytes(t))
    return h.hexdigest()[:12]


def _feed(h: Any, obj: Any) -> None:
    if isinstance(obj, torch.Tensor):
        h.update(f"T{tuple(obj.shape)}:{obj.dtype}:".encode())
        if obj.numel():
            h.update(_tensor_bytes(obj))
    elif isinstance(obj, dict):
        h.update(b"{")
        for k in sorted(obj, key=repr):
            h.update(repr(k).encode() + b":")
            _feed(h, obj[k])
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(b"[")
        for v in obj:
            _feed(h, v)
            h.update(b",")
        h.update(b"]")
    else:
        h.update(repr(obj).encode() + b";")


def state_id(optimizer: dict[str, Any] | None, rng: dict[str, Any] | None) -> str:
    """A short hash of the resume state (optimiser tensors and numbers, RNG state)."""
    h = hashlib.sha256()
    _feed(h, {"optimizer": optimizer, "rng": rng or {}})
    return h.hexdigest()[:12]


class _Sink:
    """What ``torch.save`` writes through: keeps the first OSError of the real file, since
    PyTorch's zip writer may report a failed write as its own RuntimeError without the errno."""

    def __init__(self, f: Any) -> None:
        self.f = f
        self.error: OSError | None = None

    def write(self, data: Any) -> int:
        try:
            return self.f.write(data)
        except OSError as e:
            self.error = self.error or e
            raise

    def flush(self) -> None:
        try:
            self.f.flush()
        except OSError as e:
            self.error = self.error or e
            raise


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def save_checkpoint(path: str | Path, weights: dict[str, torch.Tensor], meta: dict[str, Any], *,
                    optimizer: dict[str, Any] | None = None, rng: dict[str, Any] | None = None) -> str:
    """Write a checkpoint atomically; returns its ``checkpoint_id`` (also stored in ``meta``).

    A write that fails (no space, read-only folder) removes its temporary, leaves the previous
    file under ``path`` as it was and raises :class:`~squeezelab.outputs.OutputWriteError`."""
    path = Path(path)
    make_dir(path.parent)
    weights = {k: v.detach().cpu().clone(memory_format=torch.contiguous_format) for k, v in weights.items()}
    meta = dict(meta)
    meta["checkpoint_id"] = weights_id(weights)
    if optimizer is not None or rng is not None:
        meta["state_id"] = state_id(optimizer, rng)
    payload: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION,
                               "meta": json.dumps(meta), "weights": weights}
    if optimizer is not None:
        payload["optimizer"] = optimizer
    if rng is not None:
        payload["rng"] = rng
    tmp = _tmp_name(path)
    sink = None
    try:
        with open(tmp, "wb") as f:
            sink = _Sink(f)
            torch.save(payload, sink)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        raise write_error(path, e, "could not save the checkpoint") from None
    except RuntimeError as e:          # PyTorch's writer: the file's own error when there was one
        raise write_error(path, sink.error if sink is not None and sink.error else e,
                          "could not save the checkpoint") from None
    finally:
        with contextlib.suppress(OSError):
            if os.path.lexists(tmp):
                tmp.unlink()
    fsync_path(path.parent)
    return meta["checkpoint_id"]


def copy_checkpoint(src: str | Path, dst: str | Path) -> None:
    """Copy a checkpoint file atomically (temporary beside ``dst``, fsync, rename)."""
    src, dst = Path(src), Path(dst)
    make_dir(dst.parent)
    tmp = _tmp_name(dst)
    try:
        with open(src, "rb") as fi, open(tmp, "wb") as fo:
            shutil.copyfileobj(fi, fo, 1 << 22)
            fo.flush()
            os.fsync(fo.fileno())
        os.replace(tmp, dst)
    except OSError as e:
        raise write_error(dst, e, "could not save the checkpoint") from None
    finally:
        with contextlib.suppress(OSError):
            if os.path.lexists(tmp):
                tmp.unlink()
    fsync_path(dst.parent)


#: the temporaries of :func:`save_checkpoint` and :func:`copy_checkpoint`: ``.NAME.pt.<pid>.tmp``
TEMPORARY_GLOB = ".*.pt.*.tmp"


def remove_temporaries(folder: str | Path) -> list[str]:
    """Remove the temporaries a killed save left in ``folder``; one note per file removed.

    Call only while holding the folder's lock (no other save can be in progress)."""
    notes: list[str] = []
    folder = Path(folder)
    if not folder.is_dir():
        return notes
    for tmp in sorted(folder.glob(TEMPORARY_GLOB)):
        if not tmp.is_file() or tmp.is_symlink():
            continue
        try:
            size = tmp.stat().st_size
            tmp.unlink()
        except OSError as e:
            raise write_error(tmp, e, "could not remove the temporary file") from None
        notes.append(f"removed {tmp} ({size / 1e6:.0f} MB), left by a save that was killed")
    return notes


def resolve(path: str | Path) -> Path:
    """A checkpoint folder means its ``best.pt``; a file is itself."""
    path = Path(path)
    if path.is_dir():
        best = path / BEST
        if not best.is_file():
            raise CheckpointError(f"{path}: no {BEST} in this folder")
        return best
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint")
    return path


_ZIP_LOCAL = b"PK\x03\x04"
_DAMAGED_MEMBER = "zip member {} fails its header or CRC-32 check"
_PICKLE_PROTOCOLS = tuple(bytes([0x80, v]) for v in range(2, 6))


def _not_loadable(p: Path) -> str:
    """Why ``p`` cannot be a ``torch.save`` file, from its bytes alone ('' when it may be one).

    ``torch.save`` writes a zip archive (``PK\\x03\\x04`` ... end-of-central-directory
    record); the legacy format is a pickle (``\\x80`` + protocol).  Telling these
    apart here gives one line of our own instead of PyTorch's unpickler text.
    """
    import zipfile

    try:
        size = p.stat().st_size
        with open(p, "rb") as f:
            head = f.read(4)
    except OSError as e:
        return f"cannot be read: {e.strerror or type(e).__name__}"
    if size == 0:
        return "the file is empty"
    if head.startswith(_ZIP_LOCAL):
        try:
            with zipfile.ZipFile(p) as z:
                bad = z.testzip() if size < 2**20 else None   # CRC check only where it is cheap
        except (zipfile.BadZipFile, OSError, EOFError):
            return f"a truncated or damaged PyTorch file of {size} bytes: was it copied whole?"
        if bad is not None:
            return _DAMAGED_MEMBER.format(bad)
        return ""
    if any(head.startswith(v) for v in _PICKLE_PROTOCOLS):
        return ""
    try:
        head.decode("ascii")
        text = all(32 <= b < 127 or b in (9, 10, 13) for b in head)
    except UnicodeDecodeError:
        text = False
    return "a text file, not a PyTorch file" if text else "not a PyTorch file: unknown format"


def _load_failure(e: BaseException) -> str:
    """The reason torch.load failed, in our words (never PyTorch's message, cut or whole)."""
    name = type(e).__name__
    msg = str(e)
    if "weights_only" in msg or name == "UnpicklingError":
        return "it holds pickled Python objects, which weights_only=True refuses to load"
    if isinstance(e, (EOFError,)) or "EOF" in msg or "truncated" in msg.lower():
        return "the file ends early (truncated)"
    low = msg.lower()
    if "zip" in low or "central directory" in low or "corrupt" in low or "invalid header" in low:
        return "a damaged PyTorch file"
    return f"torch.load failed with {name}"


def _failed_member(p: Path) -> str:
    """The first zip member of ``p`` whose CRC-32 fails ('' when all pass or it is no zip); read
    only after torch.load failed, to tell a damaged file from a foreign one."""
    import zipfile

    try:
        with zipfile.ZipFile(p) as z:
            return z.testzip() or ""
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, RuntimeError):
        return ""


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read and check a checkpoint (``torch.load(weights_only=True)``; nothing is unpickled)."""
    p = resolve(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: not a file (a checkpoint is a .pt file or a folder with {BEST})")
    why = _not_loadable(p)
    if why.startswith("zip member"):
        raise CheckpointError(f"{p}: damaged checkpoint ({why})")
    if why:
        raise CheckpointError(f"{p}: not a squeezelab ACT checkpoint ({why})")
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is one message of ours
        bad = _failed_member(p)
        if bad:
            raise CheckpointError(f"{p}: damaged checkpoint ({_DAMAGED_MEMBER.format(bad)})") from None
        raise CheckpointError(f"{p}: not a squeezelab ACT checkpoint ({_load_failure(e)})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a squeezelab ACT checkpoint")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{p}: checkpoint format {payload.get('format_version')!r} is not "
                              f"{FORMAT_VERSION} (written by another version)")
    try:
        meta = json.loads(payload["meta"])
    except (KeyError, TypeError, json.JSONDecodeError):
        raise CheckpointError(f"{p}: checkpoint metadata is missing or not JSON") from None
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise CheckpointError(f"{p}: checkpoint metadata lacks {', '.join(missing)}")
    weights = payload.get("weights")
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise CheckpointError(f"{p}: checkpoint has no weights")
    recorded = str(meta["checkpoint_id"])
    actual = weights_id(weights)
    if actual != recorded:
        raise CheckpointError(f"{p}: damaged checkpoint (weights hash {actual} does not match its "
                              f"checkpoint_id {recorded}); use another copy")
    optimizer, rng = payload.get("optimizer"), payload.get("rng")
    if "state_id" in meta:
        actual = state_id(optimizer, rng)
        if actual != meta["state_id"]:
            raise CheckpointError(f"{p}: damaged checkpoint (optimiser state hash {actual} does not match "
                                  f"its state_id {meta['state_id']}); use another copy")
    return Checkpoint(path=p, meta=meta, weights=weights, optimizer=optimizer, rng=rng or {})
