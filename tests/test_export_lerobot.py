"""`squeezelab export --format lerobot`: checked against LeRobot's documented v3.0 layout
without lerobot (it cannot be installed beside our torch): info.json, features,
parquet columns and types, episode metadata, stats, tasks, the video's frames.

scripts/check_lerobot_export.py loads the same kind of export with lerobot 0.4.4
itself (in .venv-lerobot, see benchmarks/setup_lerobot_env.sh)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")

from squeezelab.cli import main  # noqa: E402
from squeezelab.episodes import QPOS_NAMES, read_episode  # noqa: E402
from squeezelab.export import ExportError  # noqa: E402
from squeezelab.export import lerobot as lr  # noqa: E402
from squeezelab.export.samples import frame, write_dataset, write_trial  # noqa: E402
from squeezelab.metrics import sigma  # noqa: E402

INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
             "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path",
             "features"}
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
STATS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
VIDEO = "observation.images.wrist"


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """Three complete pi trials of different lengths and one incomplete one, 24x32 frames."""
    d = tmp_path_factory.mktemp("src")
    write_dataset(d, 3, lengths=[40, 47, 53])
    write_trial(d, 3, steps=30, complete=False)
    return d


@pytest.fixture(scope="module")
def export(source, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lr") / "ds"
    r = lr.export_lerobot([source], out)
    assert r.episodes == 3 and r.frames == 40 + 47 + 53
    assert [p.name for p, _ in r.left_out] == ["episode_0003.hdf5"]
    return out


def _info(root: Path) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())


def test_layout_is_lerobot_v30(export):
    files = sorted(str(p.relative_to(export)) for p in export.rglob("*") if p.is_file())
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/squeezelab.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        f"videos/{VIDEO}/chunk-000/file-000.mp4",
    ]
    assert not list(export.parent.glob(".*partial"))          # the temporary folder is gone


def test_info_json(export):
    info = _info(export)
    assert set(info) == INFO_KEYS
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 15 and isinstance(info["fps"], int)
    assert info["total_episodes"] == 3 and info["total_frames"] == 140 and info["total_tasks"] == 1
    assert info["splits"] == {"train": "0:3"}
    assert info["chunks_size"] == 1000 and info["data_files_size_in_mb"] == 100
    assert info["video_files_size_in_mb"] == 200
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    for name, ft in feats.items():
        assert "/" not in name                                   # LeRobot refuses '/' in feature names
        assert set(ft) >= {"dtype", "shape", "names"}
        assert ft["dtype"] in ("float32", "float64", "int64", "bool", "video", "image", "string")
    for name in DEFAULT_FEATURES:
        assert feats[name]["shape"] == [1] and feats[name]["dtype"] == ("float32" if name == "timestamp" else "int64")
    assert feats["observation.state"] == {"dtype": "float32", "shape": [13], "names": list(QPOS_NAMES)}
    assert feats["action"] == {"dtype": "float32", "shape": [2], "names": ["move_mm", "command_width_mm"]}
    v = feats[VIDEO]
    assert v["dtype"] == "video" and v["shape"] == [24, 32, 3] and v["names"] == ["height", "width", "channels"]
    assert v["info"]["video.height"] == 24 and v["info"]["video.width"] == 32
    assert v["info"]["video.fps"] == 15 and v["info"]["video.pix_fmt"] == "yuv420p"
    assert v["info"]["video.codec"] in ("av1", "h264") and v["info"]["has_audio"] is False
    # extra features never start with "observation." (LeRobot would take them for policy state)
    extra = set(feats) - {"observation.state", "action", VIDEO, *DEFAULT_FEATURES}
    assert "privileged.pressure" in extra and "privileged.scale_weight" in extra
    assert all(not k.startswith(("observation", "action")) for k in extra)


def test_data_parquet_columns_and_values(export, source):
    info = _info(export)
    t = pq.read_table(export / "data/chunk-000/file-000.parquet")
    columns = [k for k, ft in info["features"].items() if ft["dtype"] != "video"]
    assert t.column_names == columns
    assert t.num_rows == info["total_frames"]
    assert t.schema.field("observation.state").type == pa.list_(pa.float32(), 13)
    assert t.schema.field("action").type == pa.list_(pa.float32(), 2)
    assert t.schema.field("privileged.pressure").type == pa.float64()   # shape (1,): a plain column, as LeRobot
    assert t.schema.field("timestamp").type == pa.float32()
    for k in DEFAULT_FEATURES[1:]:
        assert t.schema.field(k).type == pa.int64()
    hf = json.loads(t.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.state"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 13,
                                       "_type": "List"}
    d = t.to_pydict()
    assert d["index"] == list(range(140))
    ep = np.array(d["episode_index"])
    assert list(np.bincount(ep)) == [40, 47, 53]
    fi = np.array(d["frame_index"])
    for e, n in enumerate([40, 47, 53]):
        assert list(fi[ep == e]) == list(range(n))
        np.testing.assert_allclose(np.array(d["timestamp"])[ep == e], np.arange(n) / 15, atol=1e-6)
    assert set(d["task_index"]) == {0}
    # values are the source trial's
    src = read_episode(source / "episode_0001.hdf5")
    rows = ep == 1
    np.testing.assert_array_equal(np.array(d["observation.state"], dtype=np.float32)[rows], src.qpos)
    act = np.array(d["action"], dtype=np.float32)[rows]
    np.testing.assert_array_equal(act[:, 0], src.action[:, 0])
    np.testing.assert_array_equal(act[:, 1], read_episode(source / "episode_0001.hdf5",
                                                          extra=["command/width"]).extra["command/width"])
    np.testing.assert_array_equal(np.array(d["privileged.pressure"])[rows], src.pressure)
    np.testing.assert_array_equal(np.array(d["squeezelab.time"])[rows], src.time)
    w = np.array(d["privileged.scale_weight"])[rows]
    assert np.isfinite(w).all() and (np.diff(w) >= -1e-6).all()      # the latest reading, held
    assert w[-1] == pytest.approx(src.scale_weight[-1], abs=1e-5)


def test_episode_metadata(export, source):
    info = _info(export)
    t = pq.read_table(export / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["episode_index"] for r in t] == [0, 1, 2]
    frm = 0
    for e, row in enumerate(t):
        assert row["tasks"] == [lr.TASK]
        assert row["dataset_from_index"] == frm and row["dataset_to_index"] == frm + row["length"]
        assert row["data/chunk_index"] == 0 and row["data/file_index"] == 0
        assert row["meta/episodes/chunk_index"] == 0 and row["meta/episodes/file_index"] == 0
        assert row[f"videos/{VIDEO}/chunk_index"] == 0 and row[f"videos/{VIDEO}/file_index"] == 0
        assert row[f"videos/{VIDEO}/from_timestamp"] == pytest.approx(frm / info["fps"])
        assert row[f"videos/{VIDEO}/to_timestamp"] == pytest.approx((frm + row["length"]) / info["fps"])
        for feat in info["features"]:
            for s in STATS:
                assert f"stats/{feat}/{s}" in row, (feat, s)
        assert np.array(row[f"stats/{VIDEO}/mean"]).shape == (3, 1, 1)
        assert row["stats/observation.state/count"] == [row["length"]]
        frm = row["dataset_to_index"]
        src = source / f"episode_{e:04d}.hdf5"
        ep = read_episode(src)
        assert row["source_file"] == str(src.resolve()) and row["source_dataset"] == str(source.resolve())
        assert row["agent"] == "pi" and row["bottle"] == 0 and row["trial"] == e and row["rig"] == "sim"
        assert row["complete"] is True and row["stop_reason"] == "scale"
        assert row["sigma_pa"] == pytest.approx(sigma(ep.time, ep.pressure))
        assert row["setpoint_pa"] == pytest.approx(ep.attrs["setpoint"])
    assert frm == info["total_frames"]


def test_stats_json(export):
    info = _info(export)
    stats = json.loads((export / "meta" / "stats.json").read_text())
    assert set(stats) == set(info["features"])
    t = pq.read_table(export / "data/chunk-000/file-000.parquet").to_pydict()
    for k, ft in info["features"].items():
        assert set(stats[k]) == set(STATS), k
        if ft["dtype"] == "video":
            assert np.array(stats[k]["mean"]).shape == (3, 1, 1)
            assert 0.0 <= np.min(stats[k]["min"]) and np.max(stats[k]["max"]) <= 1.0
            continue
        assert np.array(stats[k]["mean"]).shape == tuple(ft["shape"]), k
        x = np.array(t[k], dtype=np.float64).reshape(len(t[k]), -1)
        np.testing.assert_allclose(stats[k]["mean"], x.mean(0), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(stats[k]["min"], x.min(0), rtol=1e-6)
        assert stats[k]["count"] == [140]


def test_tasks_parquet_has_the_task_as_its_index(export):
    t = pq.read_table(export / "meta" / "tasks.parquet")
    assert t.to_pydict() == {"task_index": [0], "__index_level_0__": [lr.TASK]}
    meta = json.loads(t.schema.metadata[b"pandas"])
    assert meta["index_columns"] == ["__index_level_0__"]
    pd = pytest.importorskip("pandas")
    df = pd.read_parquet(export / "meta" / "tasks.parquet")
    assert list(df.index) == [lr.TASK] and int(df.loc[lr.TASK].task_index) == 0


def test_video_has_every_frame_in_order(export, source):
    path = export / f"videos/{VIDEO}/chunk-000/file-000.mp4"
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        assert (s.width, s.height) == (32, 24) and int(s.base_rate) == 15
        frames = [(float(f.pts * f.time_base), f.to_ndarray(format="rgb24")) for f in c.decode(video=0)]
    assert len(frames) == _info(export)["total_frames"]
    times = np.array([t for t, _ in frames])
    np.testing.assert_allclose(times, np.arange(len(frames)) / 15, atol=1e-4)   # LeRobot's tolerance
    # frame k of episode 1 (starting at frame 40) is the source's frame k: the bar is where it was
    for k in (0, 5, 46):
        img = frames[40 + k][1].astype(float)
        own = np.abs(img - frame(k, 24, 32)).mean()
        others = [np.abs(img - frame(j, 24, 32)).mean() for j in (k - 1, k + 1) if j >= 0]
        assert own < 12 and own < min(others), (k, own, others)


def test_incomplete_trials_only_when_asked(source, tmp_path):
    r = lr.export_lerobot([source], tmp_path / "all", include_incomplete=True, vcodec="h264")
    assert r.episodes == 4 and r.codec == "libx264" and not r.left_out
    rows = pq.read_table(tmp_path / "all/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [x["complete"] for x in rows] == [True, True, True, False]
    info = _info(tmp_path / "all")
    assert info["features"][VIDEO]["info"]["video.codec"] == "h264"


def test_no_camera_and_teleop_trigger(tmp_path):
    src = tmp_path / "src"
    write_trial(src, 0, steps=20, image_shape=None, agent="teleop", trigger=True)
    write_trial(src, 1, steps=25, image_shape=None, agent="pi")
    r = lr.export_lerobot([src], tmp_path / "out")
    assert r.codec is None and r.frames == 45
    info = _info(tmp_path / "out")
    assert VIDEO not in info["features"] and info["video_path"] is None
    assert not (tmp_path / "out" / "videos").exists()
    d = pq.read_table(tmp_path / "out/data/chunk-000/file-000.parquet").to_pydict()
    trig = np.array(d["privileged.trigger"], dtype=float)
    assert np.isfinite(trig[:20]).all() and np.isnan(trig[20:]).all()   # pi has no trigger: NaN
    stats = json.loads((tmp_path / "out/meta/stats.json").read_text())
    assert math.isfinite(stats["privileged.trigger"]["mean"][0])


def test_refusals_are_one_line(source, tmp_path, capsys):
    other = tmp_path / "big"
    write_trial(other, 0, steps=20, image_shape=(32, 48))
    with pytest.raises(ExportError, match="camera size"):
        lr.export_lerobot([source, other], tmp_path / "x")
    assert main(["export", str(source), str(other), "--format", "lerobot", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "cannot mix camera sizes" in err and "24x32" in err and "32x48" in err
    assert not (tmp_path / "x").exists()
    assert main(["export", str(source), "--format", "lerobot", "--out", str(tmp_path / "x2")]) == 0
    assert main(["export", str(source), "--format", "lerobot", "--out", str(tmp_path / "x2")]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["export", str(source), "--format", "parquet", "--out", str(tmp_path / "x3")]) == 2


def test_a_failed_export_leaves_nothing_under_out(source, tmp_path, monkeypatch):
    calls = {"n": 0}
    real = lr.read_episode

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("disk gone")
        return real(*a, **k)

    monkeypatch.setattr(lr, "read_episode", flaky)
    with pytest.raises(RuntimeError):
        lr.export_lerobot([source], tmp_path / "out")
    assert not (tmp_path / "out").exists()
    # no temporary left; only the lock file (kept by design: removing it would race a waiting writer)
    assert [p.name for p in tmp_path.iterdir()] == [".out.lock"]


def test_killed_export_leaves_nothing_under_out(tmp_path):
    """SIGKILL in the middle: OUT never appears (only a hidden .partial folder may remain)."""
    src = tmp_path / "src"
    write_dataset(src, 6, lengths=[120] * 6, image_shape=(48, 64))
    code = (
        "import sys, os, signal\n"
        "from squeezelab.export import lerobot as lr\n"
        "real = lr.read_episode\n"
        "n = [0]\n"
        "def dying(*a, **k):\n"
        "    n[0] += 1\n"
        "    if n[0] == 4:\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    return real(*a, **k)\n"
        "lr.read_episode = dying\n"
        f"lr.export_lerobot([{str(src)!r}], {str(tmp_path / 'out')!r})\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120)
    assert p.returncode == -9
    assert not (tmp_path / "out").exists()
    assert [x.name for x in tmp_path.iterdir() if not x.name.startswith(".")] == ["src"]


def test_export_of_a_collected_folder(tmp_path):
    """End to end from `squeezelab collect` on the simulated rig (72x96 frames)."""
    src = tmp_path / "pi"
    assert main(["collect", "--agent", "pi", "--trials", "2", "--out", str(src), "--quiet"]) == 0
    out = tmp_path / "lr"
    assert main(["export", str(src), "--format", "lerobot", "--out", str(out)]) == 0
    info = _info(out)
    n = sum(h5py.File(p, "r")["time"].shape[0] for p in sorted(src.glob("episode_*.hdf5")))
    assert info["total_episodes"] == 2 and info["total_frames"] == n
    assert info["features"][VIDEO]["shape"] == [72, 96, 3]
    with av.open(str(out / f"videos/{VIDEO}/chunk-000/file-000.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == n


@pytest.mark.skipif(not (Path(__file__).parents[1] / ".venv-lerobot" / "READY").exists(),
                    reason="lerobot's own environment (benchmarks/setup_lerobot_env.sh) is not set up")
def test_lerobot_itself_loads_the_export(export):
    py = Path(__file__).parents[1] / ".venv-lerobot" / "bin" / "python"
    script = Path(__file__).parents[1] / "scripts" / "check_lerobot_export.py"
    p = subprocess.run([str(py), str(script), str(export)], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "OK: lerobot loads the export" in p.stdout


def test_files_roll_over_at_the_size_limits(source, tmp_path, monkeypatch):
    """Past LeRobot's per-file limits the next episode starts file-001 (its video at timestamp 0)."""
    monkeypatch.setattr(lr, "DATA_FILE_MB", 0.004)
    monkeypatch.setattr(lr, "VIDEO_FILE_MB", 0.001)
    out = tmp_path / "small"
    lr.export_lerobot([source], out)
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["data/file_index"] for r in rows] == [0, 1, 2]
    assert [r[f"videos/{VIDEO}/file_index"] for r in rows] == [0, 1, 2]
    assert all(r[f"videos/{VIDEO}/from_timestamp"] == 0.0 for r in rows)
    for r in rows:
        data = pq.read_table(out / f"data/chunk-000/file-{r['data/file_index']:03d}.parquet")
        assert data.column("index").to_pylist() == list(range(r["dataset_from_index"], r["dataset_to_index"]))
        with av.open(str(out / f"videos/{VIDEO}/chunk-000/file-{r[f'videos/{VIDEO}/file_index']:03d}.mp4")) as c:
            assert sum(1 for _ in c.decode(video=0)) == r["length"]


def test_action_move_alone(source, tmp_path, capsys):
    """--action move: the paper's 1-d relative move, shape (1,) -- a plain float column."""
    assert main(["export", str(source), "--format", "lerobot", "--action", "move", "--out", str(tmp_path / "m")]) == 0
    info = _info(tmp_path / "m")
    assert info["features"]["action"] == {"dtype": "float32", "shape": [1], "names": ["move_mm"]}
    t = pq.read_table(tmp_path / "m/data/chunk-000/file-000.parquet")
    assert t.schema.field("action").type == pa.float32()
    stats = json.loads((tmp_path / "m/meta/stats.json").read_text())
    assert np.array(stats["action"]["mean"]).shape == (1,)
    assert main(["export", str(source), "--format", "lerobot", "--action", "width", "--out", str(tmp_path / "w")]) == 2
    assert "--action" in capsys.readouterr().err
