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
trial an evaluation produces.  No class is ever pickled, so loading cannot
run code: files are read with ``torch.load(weights_only=True)`` only.

Writes are atomic: a temporary file in the same folder, flushed to disk,
then renamed over the target.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from squeezelab.agents.act._torch import torch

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


def weights_id(weights: dict[str, torch.Tensor]) -> str:
    """A short hash of the weights (names, shapes, dtypes and bytes), stable across saves."""
    h = hashlib.sha256()
    for name in sorted(weights):
        t = weights[name].detach().cpu()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        if t.numel():
            # reshape(-1) gives unit stride whatever the memory format (channels-last weights)
            h.update(t.clone(memory_format=torch.contiguous_format).reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:12]


def save_checkpoint(path: str | Path, weights: dict[str, torch.Tensor], meta: dict[str, Any], *,
                    optimizer: dict[str, Any] | None = None, rng: dict[str, Any] | None = None) -> str:
    """Write a checkpoint atomically; returns its ``checkpoint_id`` (also stored in ``meta``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().cpu().clone(memory_format=torch.contiguous_format) for k, v in weights.items()}
    meta = dict(meta)
    meta["checkpoint_id"] = weights_id(weights)
    payload: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION,
                               "meta": json.dumps(meta), "weights": weights}
    if optimizer is not None:
        payload["optimizer"] = optimizer
    if rng is not None:
        payload["rng"] = rng
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return meta["checkpoint_id"]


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
            return f"a damaged PyTorch file (member {bad} fails its checksum)"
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
    if "zip" in msg.lower() or "central directory" in msg.lower():
        return "a damaged PyTorch file"
    return f"torch.load failed with {name}"


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read and check a checkpoint (``torch.load(weights_only=True)``; nothing is unpickled)."""
    p = resolve(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: not a file (a checkpoint is a .pt file or a folder with {BEST})")
    why = _not_loadable(p)
    if why:
        raise CheckpointError(f"{p}: not a squeezelab ACT checkpoint ({why})")
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is one message of ours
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
    return Checkpoint(path=p, meta=meta, weights=weights, optimizer=payload.get("optimizer"),
                      rng=payload.get("rng") or {})
