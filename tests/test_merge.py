"""`squeezelab merge`: several folders or rigs into one dataset, renumbered, with provenance;
incompatible inputs and duplicates are refused with one line (exit code 2)."""

from __future__ import annotations

import hashlib
import json
import shutil

import h5py
import numpy as np
import pytest

from squeezelab.cli import main
from squeezelab.episodes import SOURCE_ATTRS, list_episodes, read_episode, read_manifest
from squeezelab.export import ExportError
from squeezelab.export.merge import merge
from squeezelab.export.samples import write_dataset, write_trial


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture
def rigs(tmp_path):
    a, b = tmp_path / "rig_a", tmp_path / "rig_b"
    write_dataset(a, 3, rig="lab-left", bottle=0)
    write_dataset(b, 2, rig="lab-right", bottle=0, agent="teleop", trigger=True, seed=7)
    write_trial(b, 2, steps=20, complete=False, rig="lab-right", bottle=1, seed=7)
    return a, b


def test_two_rigs_merge_with_provenance(rigs, tmp_path):
    a, b = rigs
    before = {p: _sha(p) for p in list_episodes(a) + list_episodes(b)}
    out = tmp_path / "merged"
    r = merge([a, b], out)
    assert r.trials == 6
    files = list_episodes(out)
    assert [p.name for p in files] == [f"episode_{i:04d}.hdf5" for i in range(6)]
    sources = [(a, 0), (a, 1), (a, 2), (b, 0), (b, 1), (b, 2)]
    bottles = []
    for i, (p, (folder, idx)) in enumerate(zip(files, sources)):
        src = folder / f"episode_{idx:04d}.hdf5"
        with h5py.File(p, "r") as f, h5py.File(src, "r") as g:
            at = dict(f.attrs)
            assert set(SOURCE_ATTRS) <= set(at)
            assert at["source_folder"] == str(folder.resolve()) and at["source_file"] == src.name
            assert at["source_rig"] == ("lab-left" if folder == a else "lab-right")
            assert at["source_index"] == idx and at["source_trial"] == idx and at["source_run"] == 0
            assert at["source_sha256"] == before[src]
            assert at["trial"] == i
            bottles.append(int(at["bottle"]))
            # the data is the source's, byte for byte
            for name in ("observations/qpos", "action", "observations/pressure", "time", "scale/weight",
                         "observations/images/wrist"):
                np.testing.assert_array_equal(f[name][...], g[name][...])
            for k, v in g.attrs.items():
                if k not in ("trial", "bottle"):
                    assert np.array_equal(f.attrs[k], v) if isinstance(v, np.ndarray) else f.attrs[k] == v, k
    # bottle 0 of rig A and bottle 0 of rig B are different bottles
    assert bottles == [0, 0, 0, 1, 1, 2]
    m = read_manifest(out)
    assert [t["file"] for t in m["trials"]] == [p.name for p in files]
    assert [t["source_rig"] for t in m["trials"]] == ["lab-left"] * 3 + ["lab-right"] * 3
    assert [t["complete"] for t in m["trials"]] == [True] * 5 + [False]     # nothing lost
    assert [x["source_folder"] for x in m["runs"]] == [str(a.resolve()), str(b.resolve())]
    assert [(x["folder"], x["trials"]) for x in m["merged_from"]] == [(str(a.resolve()), 3), (str(b.resolve()), 3)]
    assert {p: _sha(p) for p in before} == before                           # sources untouched
    ep = read_episode(files[4])
    assert ep.agent == "teleop" and ep.attrs["source_rig"] == "lab-right"


def test_merging_a_merged_dataset_keeps_the_first_provenance_and_refuses_repeats(rigs, tmp_path):
    a, b = rigs
    m1 = tmp_path / "m1"
    merge([a], m1)
    c = tmp_path / "rig_c"
    write_dataset(c, 1, rig="lab-third", seed=3)
    m2 = tmp_path / "m2"
    merge([m1, c], m2)
    with h5py.File(list_episodes(m2)[0], "r") as f:
        assert f.attrs["source_folder"] == str(a.resolve()) and f.attrs["source_rig"] == "lab-left"
    with h5py.File(list_episodes(m2)[3], "r") as f:
        assert f.attrs["source_rig"] == "lab-third" and f.attrs["trial"] == 3
    # A's trials are in m1 already: merging m1 with A again would duplicate them
    with pytest.raises(ExportError, match="same trial"):
        merge([m1, a], tmp_path / "m3")
    assert not (tmp_path / "m3").exists()


def test_refusals_are_one_line_with_exit_2(rigs, tmp_path, capsys):
    a, b = rigs
    copy = tmp_path / "copy"
    copy.mkdir()
    shutil.copy(a / "episode_0001.hdf5", copy / "episode_0000.hdf5")
    big = tmp_path / "big"
    write_trial(big, 0, image_shape=(48, 64))
    newer = tmp_path / "newer"
    write_trial(newer, 0, schema_version=99)
    cases = [
        ([a, a], "given twice"),
        ([a, copy], "same trial"),
        ([a, big], "cannot merge camera sizes 24x32 and 48x64"),
        ([a, newer], "cannot merge schema versions"),
    ]
    for inputs, msg in cases:
        out = tmp_path / "out"
        code = main(["merge", *map(str, inputs), "--out", str(out)])
        err = capsys.readouterr().err
        assert code == 2, inputs
        assert msg in err and len(err.strip().splitlines()) <= 2, err      # one message (may wrap once)
        assert not out.exists()
    assert main(["merge", str(a), "--out", str(tmp_path / "ok")]) == 0
    assert main(["merge", str(b), "--out", str(tmp_path / "ok")]) == 2
    assert "exists" in capsys.readouterr().err


def test_merge_of_collected_folders(tmp_path):
    """End to end: two `squeezelab collect` runs (different seeds, one without a camera would be refused)."""
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["collect", "--agent", "pi", "--trials", "1", "--out", str(a), "--quiet"]) == 0
    assert main(["collect", "--agent", "pi", "--trials", "1", "--seed", "5", "--out", str(b), "--quiet"]) == 0
    assert main(["merge", str(a), str(b), "--out", str(tmp_path / "m")]) == 0
    m = read_manifest(tmp_path / "m")
    assert len(m["trials"]) == 2 and {t["source_rig"] for t in m["trials"]} == {"sim"}
    assert json.loads(json.dumps(m))       # plain JSON
