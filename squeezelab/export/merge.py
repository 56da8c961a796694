"""One squeezelab dataset from several folders or rigs (``squeezelab merge DIR... --out OUT``).

Every finished trial of every input (complete or not: nothing is lost) is copied
byte for byte, in input order and trial order, to ``OUT/episode_NNNN.hdf5`` with
``NNNN`` = 0, 1, 2, ...; its root attributes then get

* ``trial`` = the new index and ``bottle`` = a new bottle number (bottles of
  different folders are different bottles), ``dataset_id`` = OUT's;
* the provenance: ``source_folder`` (absolute path), ``source_file``, ``source_rig``
  (the config's ``rig.name``), ``source_run`` (the run of the source manifest that
  recorded it), ``source_index`` (its file's index), ``source_trial``, ``source_bottle``
  and ``source_sha256`` (of the source file's bytes) -- a trial merged again keeps its
  first provenance.

``OUT/manifest.json`` lists the runs of every source (with ``source_folder`` and
``source_rig``), one entry per trial with its provenance, and ``merged_from``.

Refused with one line (exit code 2): trials of different ``schema_version``s, trials
with a gripper whose camera sizes differ (one with frames and one without counts as
different) or whose control rates differ, the same source file twice (same path, or the
same bytes: a copy, or a trial merged before whose ``source_sha256`` matches), the same
trial twice by content (:func:`content_digest`: its step data and its draws, not its time
stamps -- two runs with the same seed record the same trials in files whose bytes differ
only by time stamps), an OUT that exists (without ``overwrite``) and an OUT that is, or is
inside or around, an input.  ``drop_duplicates`` drops the later copies instead (each
reported in ``MergeResult.dropped``).  A trial file that is unreadable or inconsistent
is left out by name (``MergeResult.left_out``, and ``left_out`` in the manifest); the
rest is merged.  OUT is written through :func:`squeezelab.export.output_folder`: locked,
in a temporary folder beside it, published at the end.
"""

from __future__ import annotations

import hashlib
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import h5py
import numpy as np

from squeezelab import SCHEMA_VERSION, __version__
from squeezelab.episodes import (
    AGE, BOTTLE_TIME, SCALE_TIME, SOURCE_ATTRS, TIME, TIMING_ACTUAL, TIMING_COMPUTE, TIMING_SCHEDULED,
    TIMING_TICK, EpisodeError, episode_name, manifest_entry, open_episode, read_manifest, rebuild_manifest,
    write_manifest,
)
from squeezelab.export import (
    ExportError, TrialRef, camera_label, find_trials, h5_file, output_folder,
)
from squeezelab.metrics import sigma
from squeezelab.outputs import describe_oserror

#: Datasets left out of a trial's content digest: time stamps (the clock's, which differ
#: from one run to the next even when everything measured is the same) and the timing
#: of the loop and the sensors' ages (measured on that clock).
DIGEST_SKIP = frozenset((TIME, TIMING_TICK, TIMING_SCHEDULED, TIMING_ACTUAL, TIMING_COMPUTE, SCALE_TIME,
                         BOTTLE_TIME, AGE))
#: Root attributes in the digest: the trial's draws (where it started, what it aimed at,
#: the seed), and the bottle's parameters (``bottle_*``).  Not its run, its time stamps,
#: its software, its index or bottle number (merge renumbers them) or its provenance.
DIGEST_ATTRS = ("p_rest", "p_init", "p_upright", "setpoint", "seed")


@dataclass
class MergeResult:
    out: Path
    trials: int
    sources: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0
    #: (dropped file, the file already in the result with the same trial), with ``drop_duplicates``
    dropped: list[tuple[Path, Path]] = field(default_factory=list)
    #: (file, reason): unreadable or inconsistent trial files, not merged
    left_out: list[tuple[Path, str]] = field(default_factory=list)
    #: what the merge noticed and worked around (a source's damaged manifest rebuilt from its files)
    notes: list[str] = field(default_factory=list)


def _digest_value(h, v: Any) -> None:
    if isinstance(v, bytes):
        v = v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        h.update(repr((v.dtype.str, v.shape)).encode())
        h.update(np.ascontiguousarray(v).tobytes())
        return
    if isinstance(v, np.generic):
        v = v.item()
    h.update(repr((type(v).__name__, v)).encode())


def content_digest(path: Path) -> str:
    """The sha256 of what a trial IS, not of its file: every dataset but the time stamps
    (:data:`DIGEST_SKIP`) -- pressure, qpos, action, images, phase, trigger, scale weights,
    bottle pressure, ... -- by name, dtype, shape and bytes, and its draws
    (:data:`DIGEST_ATTRS` and ``bottle_*`` attributes).  Two runs with the same seed on the
    virtual clock give trials with equal digests in files whose bytes differ; a trial
    merged before keeps its digest (merge changes only indices and provenance)."""
    h = hashlib.sha256()
    f = open_episode(path)
    try:
        names: list[str] = []
        f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
        for name in sorted(names):
            if name in DIGEST_SKIP:
                continue
            h.update(b"\0ds\0" + name.encode())
            _digest_value(h, f[name][...])
        for k in sorted(f.attrs):
            if k in DIGEST_ATTRS or k.startswith("bottle_"):
                h.update(b"\0at\0" + k.encode())
                _digest_value(h, f.attrs[k])
    except (OSError, RuntimeError, KeyError) as e:
        raise EpisodeError(f"{path}: unreadable data ({str(e).splitlines()[0] if str(e) else type(e).__name__})") \
            from None
    finally:
        f.close()
    return h.hexdigest()


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _run_of(manifest: dict[str, Any], index: int | None) -> int | None:
    """The position in ``manifest['runs']`` of the run that recorded trial file ``index``."""
    if index is None:
        return None
    run = None
    for k, r in enumerate(manifest.get("runs", [])):
        first = r.get("first_trial")
        if isinstance(first, int) and first <= index:
            run = k
    return run


def _check(refs: list[TrialRef]) -> None:
    versions = {}
    for r in refs:
        versions.setdefault(r.schema_version, r)
    if len(versions) > 1:
        (va, ra), (vb, rb) = list(versions.items())[:2]
        raise ExportError(f"cannot merge schema versions {va} and {vb}: {ra.path} and {rb.path}")
    cams = {}
    for r in refs:
        if r.has_gripper:
            cams.setdefault(r.image_shape, r)
    if len(cams) > 1:
        (ca, ra), (cb, rb) = list(cams.items())[:2]
        raise ExportError(f"cannot merge camera sizes {camera_label(ca)} and {camera_label(cb)}: "
                          f"{ra.path} and {rb.path}")
    rates = {}
    for r in refs:
        if r.has_gripper:                     # manual trials have no control loop
            rates.setdefault(r.rate_hz, r)
    if len(rates) > 1:
        (fa, ra), (fb, rb) = list(rates.items())[:2]
        raise ExportError(f"cannot merge control rates {fa:g} Hz and {fb:g} Hz: {ra.path} and {rb.path}")


def merge(inputs: Iterable[str | Path], out: str | Path, *, overwrite: bool = False,
          drop_duplicates: bool = False, progress: Callable[[int, int, Path], None] | None = None,
          on_drop: Callable[[Path, Path], None] | None = None) -> MergeResult:
    t_start = time.perf_counter()
    notes: list[str] = []
    inputs = [inputs] if isinstance(inputs, (str, Path)) else list(inputs)
    out = Path(out)
    with output_folder(out, overwrite=overwrite, inputs=inputs) as root:
        found, left_out = find_trials(inputs)
        if not found:
            raise ExportError("no trials to merge" + (f" ({len(left_out)} left out: {left_out[0][0]}: {left_out[0][1]})"
                                                      if left_out else ""))

        _check(found)           # incompatible inputs first: a clearer refusal than a duplicate of them

        # Identity: a source file's bytes, or for a trial merged before, its first source's;
        # and its content (step data and draws), whatever its file's time stamps.
        seen_path: dict[Path, Path] = {}
        seen_hash: dict[str, Path] = {}
        seen_content: dict[str, Path] = {}
        dropped: list[tuple[Path, Path]] = []
        refs: list[TrialRef] = []
        ident: list[str] = []
        for r in found:
            real = r.path.resolve()
            if real in seen_path:
                raise ExportError(f"{r.path}: the same trial file is given twice")
            seen_path[real] = r.path
            src_sha = str(r.attrs.get("source_sha256") or "")
            try:
                digest = src_sha if src_sha not in ("", "null") else file_sha256(r.path)
                content = content_digest(r.path)
            except (EpisodeError, OSError) as e:
                why = str(e).removeprefix(f"{r.path}: ") if isinstance(e, EpisodeError) else describe_oserror(e)
                left_out.append((r.path, "not a usable trial file: " + why))
                continue
            first = seen_hash.get(digest) or seen_content.get(content)
            if first is not None:
                if drop_duplicates:
                    dropped.append((r.path, first))
                    if on_drop is not None:
                        on_drop(r.path, first)
                    continue
                how = f"sha256 {digest[:12]}" if digest in seen_hash else "the same step data and draws"
                raise ExportError(f"{r.path} and {first} are the same trial ({how}); it would be merged twice "
                                  "(--drop-duplicates keeps the first and drops the copies)")
            seen_hash[digest] = r.path
            seen_content[content] = r.path
            refs.append(r)
            ident.append(digest)
        if not refs:
            raise ExportError(f"no trials to merge ({len(left_out)} left out: {left_out[0][0]}: {left_out[0][1]})")

        manifests: dict[Path, dict[str, Any]] = {}
        for r in refs:
            if r.folder not in manifests:
                try:
                    manifests[r.folder] = read_manifest(r.folder)
                except EpisodeError as e:      # a damaged manifest: the trial files are the truth
                    manifests[r.folder], _ = rebuild_manifest(r.folder)
                    notes.append(f"{e}; its trials are merged from their files (their runs are unknown)")

        bottles: dict[tuple[str, Any], int] = {}
        entries: list[dict[str, Any]] = []
        runs: list[dict[str, Any]] = []
        sources: dict[Path, dict[str, Any]] = {}
        for folder, m in manifests.items():
            rig = next((r.rig for r in refs if r.folder == folder), None)
            for k, run in enumerate(m.get("runs", [])):
                runs.append({**run, "source_folder": str(folder.resolve()), "source_rig": rig, "source_run": k})
        for i, (r, digest) in enumerate(zip(refs, ident)):
            if progress is not None:
                progress(i, len(refs), r.path)
            dst = root / episode_name(i)
            tmp = dst.with_name("." + dst.name + ".partial")
            shutil.copyfile(r.path, tmp)
            a = r.attrs
            merged_before = a.get("source_sha256") not in (None, "", "null")
            src_bottle = a.get("bottle")
            bkey = (str(a.get("source_folder")) if merged_before else str(r.folder.resolve()),
                    a.get("source_bottle") if merged_before else src_bottle)
            bottle = bottles.setdefault(bkey, len(bottles))
            if merged_before:                   # keep its first provenance
                prov = {k: a.get(k) for k in SOURCE_ATTRS}
            else:
                prov = {
                    "source_folder": str(r.folder.resolve()),
                    "source_file": r.path.name,
                    "source_rig": r.rig or "",
                    "source_run": _run_of(manifests[r.folder], r.index),
                    "source_index": r.index if r.index is not None else -1,
                    "source_trial": a.get("trial", -1),
                    "source_bottle": src_bottle if src_bottle is not None else -1,
                    "source_sha256": digest,
                }
            if prov.get("source_run") is None:
                prov["source_run"] = -1
            with h5_file(tmp, "r+") as f:
                for k, v in prov.items():
                    f.attrs[k] = v
                f.attrs["trial"] = i
                f.attrs["bottle"] = bottle
                f.attrs["merged_by"] = __version__
                t = f["time"][...]
                p = f["observations/pressure"][...]
            tmp.rename(dst)
            s = sigma(t, p)
            entry = manifest_entry(dst, {**a, "trial": i, "bottle": bottle}, len(t), s)
            entry.update({k: (v.item() if hasattr(v, "item") else v) for k, v in prov.items()})
            entries.append(entry)
            src = sources.setdefault(r.folder, {"folder": str(r.folder.resolve()), "rig": r.rig, "trials": 0,
                                                "first": i})
            src["trials"] += 1
        manifest = {"schema_version": refs[0].schema_version if refs[0].schema_version is not None else SCHEMA_VERSION,
                    "created": entries[0]["finished"] if entries else None, "runs": runs, "trials": entries,
                    "merged_from": list(sources.values()),
                    "left_out": [{"file": str(p), "reason": why} for p, why in left_out],
                    "dropped_duplicates": [{"file": str(p), "same_as": str(q)} for p, q in dropped]}
        manifest["schema_version"] = int(manifest["schema_version"])
        write_manifest(root, manifest)
    return MergeResult(out=out, trials=len(entries), sources=list(sources.values()), notes=notes,
                       seconds=time.perf_counter() - t_start, dropped=dropped, left_out=left_out)
