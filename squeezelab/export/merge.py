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
same bytes: a copy, or a trial merged before whose ``source_sha256`` matches), and an
OUT that exists.  OUT is written in a temporary folder and renamed at the end.
"""

from __future__ import annotations

import hashlib
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import h5py

from squeezelab import SCHEMA_VERSION, __version__
from squeezelab.episodes import (
    SOURCE_ATTRS, episode_name, manifest_entry, read_manifest, write_manifest,
)
from squeezelab.export import ExportError, TrialRef, atomic_folder, camera_label, find_trials
from squeezelab.metrics import sigma


@dataclass
class MergeResult:
    out: Path
    trials: int
    sources: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0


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


def merge(inputs: Iterable[str | Path], out: str | Path, *,
          progress: Callable[[int, int, Path], None] | None = None) -> MergeResult:
    t_start = time.perf_counter()
    inputs = [inputs] if isinstance(inputs, (str, Path)) else list(inputs)
    out = Path(out)
    if out.exists() and not (out.is_dir() and not any(out.iterdir())):
        raise ExportError(f"{out} exists; merge writes a new folder")
    refs = find_trials(inputs)
    if not refs:
        raise ExportError("no trials to merge")
    _check(refs)

    # Identity: a source file's bytes, or for a trial merged before, its first source's.
    seen_path: dict[Path, Path] = {}
    seen_hash: dict[str, Path] = {}
    ident: list[str] = []
    for r in refs:
        real = r.path.resolve()
        if real in seen_path:
            raise ExportError(f"{r.path}: the same trial file is given twice")
        seen_path[real] = r.path
        digest = str(r.attrs.get("source_sha256") or "") or file_sha256(r.path)
        if digest in seen_hash:
            raise ExportError(f"{r.path} and {seen_hash[digest]} are the same trial (sha256 {digest[:12]}); "
                              "it would be merged twice")
        seen_hash[digest] = r.path
        ident.append(digest)

    manifests: dict[Path, dict[str, Any]] = {}
    for r in refs:
        if r.folder not in manifests:
            manifests[r.folder] = read_manifest(r.folder)

    bottles: dict[tuple[str, Any], int] = {}
    entries: list[dict[str, Any]] = []
    runs: list[dict[str, Any]] = []
    sources: dict[Path, dict[str, Any]] = {}
    with atomic_folder(out) as root:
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
            with h5py.File(tmp, "r+") as f:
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
                    "merged_from": list(sources.values())}
        manifest["schema_version"] = int(manifest["schema_version"])
        write_manifest(root, manifest)
    return MergeResult(out=out, trials=len(entries), sources=list(sources.values()),
                       seconds=time.perf_counter() - t_start)
