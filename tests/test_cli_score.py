"""``squeezelab score`` and ``squeezelab plot`` end to end, through the CLI's own ``main``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from squeezelab import cli
from squeezelab.cli import main
from squeezelab.episodes import PRESSURE, TIME, episode_name
from squeezelab.scoring import bootstrap_auc
from fakes.trials import RATE, write_trial

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def wide_console():
    """Rich wraps at 80 columns when not on a terminal; give the tables room."""
    saved = (cli.console._width, cli.err_console._width)
    cli.console.width = 250
    cli.err_console.width = 250
    yield
    cli.console._width, cli.err_console._width = saved


def _trial(path: Path, sigma_after: float, *, agent: str = "pi", trained_on: str | None = None,
           seconds: float = 8.0, gripper: bool = True, complete: bool = True, trial: int = 0) -> Path:
    """A trial whose σ after 2 s is exactly ``sigma_after`` (±σ alternating, even count),
    with a 3000 Pa transient before 2 s that a missing discard would not hide."""
    t = np.arange(int(seconds * RATE)) / RATE
    after = t >= 2.0
    n = int(after.sum())
    assert n % 2 == 0
    p = np.full(len(t), 104_000.0)
    p[after] = 101_000.0 + sigma_after * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    st = np.arange(0.0, seconds, 1 / 3.5)
    sw = np.maximum(0.0, 1.2 * (st - 1.0))
    return write_trial(path, t, p, scale_time=st, scale_weight=sw, agent=agent, trained_on=trained_on,
                       gripper=gripper, complete=complete, trial=trial)


def _dataset(folder: Path, sigmas: list[float], **kw) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, s in enumerate(sigmas):
        _trial(folder / episode_name(i), s, trial=i, **kw)
    return folder


def _json(capsys) -> dict:
    out = capsys.readouterr().out
    return json.loads(out)            # fails if anything but the JSON is on stdout


def test_json_has_the_hand_computed_scores_and_nothing_else_on_stdout(tmp_path: Path, capsys) -> None:
    a = _dataset(tmp_path / "pi", [20.0, 30.0, 40.0])
    b = _dataset(tmp_path / "tel", [100.0, 150.0], agent="teleop")
    assert main(["score", str(a), str(b), "--json"]) == 0
    d = _json(capsys)
    sig = sorted(round(t["sigma_pa"], 9) for t in d["trials"])
    assert sig == [20.0, 30.0, 40.0, 100.0, 150.0]
    assert all(t["flow_g_s"] == pytest.approx(1.2) for t in d["trials"])      # scale: 1.2 g/s after 1 s
    g = {x["key"]: x for x in d["groups"]}
    assert g["pi"]["n"] == 3 and g["pi"]["mean"] == pytest.approx(30.0) and g["pi"]["sd"] == pytest.approx(10.0)
    assert g["teleop"]["median"] == pytest.approx(125.0)
    (pair,) = d["pairs"]
    assert (pair["a"], pair["b"]) == ("pi", "teleop") and pair["auc"] == 1.0
    # sd teleop = sqrt(1250) = 35.36; z = 95 / sqrt(100 + 1250) = 2.5856 -> Φ = 0.99514
    assert pair["gaussian_p"] == pytest.approx(0.99514, abs=1e-4)
    assert d["histogram"]["counts"]["pi"][:2] == [1, 2]                       # 20 | 30, 40
    assert d["discard_s"] == 2.0 and d["group_by"] == "agent"


def test_discard_option_changes_the_window(tmp_path: Path, capsys) -> None:
    f = _trial(tmp_path / episode_name(0), 10.0)
    assert main(["score", str(f), "--json", "--discard", "0"]) == 0
    s0 = _json(capsys)["trials"][0]["sigma_pa"]
    with h5py.File(f, "r") as h:
        p = h[PRESSURE][...]
    assert s0 == pytest.approx(float(np.std(p)))       # every sample, the transient included
    assert s0 > 1000
    assert main(["score", str(f), "--json"]) == 0
    assert _json(capsys)["trials"][0]["sigma_pa"] == pytest.approx(10.0)


def test_bad_inputs_are_reported_and_left_out(tmp_path: Path, capsys) -> None:
    ds = _dataset(tmp_path / "ds", [25.0, 35.0])
    good = (ds / episode_name(0)).read_bytes()
    (ds / episode_name(2)).write_text("this is not HDF5\n")
    (ds / episode_name(3)).write_bytes(good[: len(good) // 2])
    (ds / episode_name(4)).write_bytes(good)
    with h5py.File(ds / episode_name(4), "a") as h:
        del h[TIME]
    _trial(ds / episode_name(5), 30.0, complete=False)
    _trial(ds / episode_name(6), 30.0, seconds=1.0)
    empty = tmp_path / "empty"
    empty.mkdir()
    rc = main(["score", str(ds), str(empty), str(tmp_path / "missing"), "--brief"])
    out = capsys.readouterr().out
    assert rc == 0                                      # two trials were scored
    for name, words in ((episode_name(2), "not an HDF5 file"), (episode_name(3), "unreadable"),
                        (episode_name(4), f"missing /{TIME}"), (episode_name(5), "incomplete"),
                        (episode_name(6), "too short")):
        line = next((ln for ln in out.splitlines() if name in ln and "Left out" not in ln), "")
        assert str(ds / name) in line and words in line, (name, out)
    assert f"input {empty}: no trial files" in out
    assert f"input {tmp_path / 'missing'}: no such file or folder" in out
    assert "Left out: 5 trial file(s) (1 incomplete, 1 too short, 3 unreadable)" in out

    assert main(["score", str(ds), str(empty), "--json"]) == 0
    d = _json(capsys)
    reasons = {Path(x["path"]).name: x["reason"] for x in d["left_out"]}
    assert reasons == {episode_name(2): "unreadable", episode_name(3): "unreadable",
                       episode_name(4): "unreadable", episode_name(5): "incomplete", episode_name(6): "too short"}
    assert d["groups"][0]["left_out"] == {"incomplete": 1, "too short": 1, "unreadable": 0}
    assert [p["path"] for p in d["problems"]] == [str(empty)]


def test_exit_1_only_when_nothing_could_be_scored(tmp_path: Path, capsys) -> None:
    ds = tmp_path / "bad"
    ds.mkdir()
    (ds / episode_name(0)).write_text("garbage")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["score", str(ds), str(empty)]) == 1
    captured = capsys.readouterr()
    assert "nothing could be scored" in captured.err
    assert f"{ds / episode_name(0)}: unreadable" in captured.out
    assert main(["score", str(empty), "--json"]) == 1
    d = _json(capsys)
    assert d["trials"] == [] and d["problems"][0]["path"] == str(empty)


def test_score_never_modifies_its_inputs(tmp_path: Path, capsys) -> None:
    ds = _dataset(tmp_path / "ds", [10.0, 20.0])
    files = sorted(ds.iterdir())
    before = {f: (f.read_bytes(), f.stat().st_mtime_ns) for f in files}
    for f in files:
        f.chmod(0o444)
    try:
        assert main(["score", str(ds), "--json"]) == 0
    finally:
        for f in files:
            f.chmod(0o644)
    capsys.readouterr()
    assert sorted(ds.iterdir()) == files
    assert {f: (f.read_bytes(), f.stat().st_mtime_ns) for f in files} == before


def test_by_dataset_and_the_paper_reference(tmp_path: Path, capsys) -> None:
    pi_eval = _dataset(tmp_path / "pi_eval", [60.0, 90.0, 120.0], agent="act", trained_on="pi")
    tel_eval = _dataset(tmp_path / "tel_eval", [100.0, 150.0, 210.0], agent="act", trained_on="teleop")
    assert main(["score", str(pi_eval), str(tel_eval), "--reference", "paper", "--brief"]) == 0
    out = capsys.readouterr().out
    assert "act:pi" in out and "act:teleop" in out
    assert "paper Π_PI" in out and "93 ± 30" in out and "paper Π_Teleop" in out and "144 ± 56" in out
    assert "78.0 %" in out                                              # the paper's P, beside ours

    assert main(["score", str(pi_eval), str(tel_eval), "--by", "dataset", "--json", "--reference", "paper"]) == 0
    d = _json(capsys)
    assert [g["key"] for g in d["groups"]] == [str(pi_eval), str(tel_eval)]
    assert [g["paper"]["label"] for g in d["groups"]] == ["Π_PI", "Π_Teleop"]
    assert d["pairs"][0]["paper_p"] == 0.78
    assert d["paper"]["manual"]["best"] == 105.0


def test_bootstrap_is_deterministic_across_runs(tmp_path: Path, capsys) -> None:
    a = _dataset(tmp_path / "a", [20.0, 45.0, 60.0, 80.0, 95.0, 110.0, 33.0, 71.0])
    b = _dataset(tmp_path / "b", [50.0, 70.0, 90.0, 130.0, 66.0, 101.0, 150.0, 85.0], agent="teleop")
    runs = []
    for _ in range(2):
        assert main(["score", str(a), str(b), "--json"]) == 0
        runs.append(_json(capsys)["pairs"][0])
    assert runs[0] == runs[1]
    assert runs[0]["auc_lo"] < runs[0]["auc"] < runs[0]["auc_hi"]
    # --seed and --bootstrap reach the bootstrap: the interval is the library's for that seed
    assert main(["score", str(a), str(b), "--json", "--seed", "5", "--bootstrap", "700"]) == 0
    d = _json(capsys)
    other = d["pairs"][0]
    sig = {k: [t["sigma_pa"] for t in d["trials"] if t["group"] == k] for k in ("pi", "teleop")}
    assert (other["auc_lo"], other["auc_hi"]) == pytest.approx(bootstrap_auc(sig["pi"], sig["teleop"], reps=700, seed=5))
    assert d["bootstrap"]["seed"] == 5 and d["bootstrap"]["reps"] == 700
    assert other["auc"] == runs[0]["auc"]


@pytest.mark.parametrize("args", [["--by", "bottle"], ["--discard", "-1"], ["--discard", "nan"],
                                  ["--reference", "thesis"]])
def test_bad_options_are_usage_errors(tmp_path: Path, capsys, args) -> None:
    f = _trial(tmp_path / episode_name(0), 10.0)
    assert main(["score", str(f), *args]) == 2


# ---------------------------------------------------------------------------
# Plots
# ---------------------------------------------------------------------------


def test_score_plot_writes_the_histograms(tmp_path: Path, capsys) -> None:
    pytest.importorskip("matplotlib")
    from squeezelab.plots import histogram_figure
    from squeezelab.scoring import score_paths

    a = _dataset(tmp_path / "man", [110.0, 300.0, 900.0], agent="manual", gripper=False)
    b = _dataset(tmp_path / "tel", [80.0, 100.0, 130.0], agent="teleop")
    png = tmp_path / "out" / "hist.png"
    assert main(["score", str(a), str(b), "--plot", str(png), "--json", "--reference", "paper"]) == 0
    captured = capsys.readouterr()
    json.loads(captured.out)                           # still only JSON on stdout
    assert f"wrote {png}" in captured.err
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000

    fig = histogram_figure(score_paths([a, b], reference="paper"))
    axes = fig.axes
    assert len(axes) == 2                              # one panel per group
    # each panel: 16 regular bars + the > 400 bar; 900 Pa lands in the last one
    heights = [bar.get_height() for bar in axes[0].patches]
    assert len(heights) == 17 and heights[-1] == 1 and sum(heights) == 3
    assert [t.get_text() for t in axes[-1].get_xticklabels()][-1] == ">400"
    assert any("mean" in t.get_text() for t in axes[0].get_legend().get_texts())


def test_plot_command_draws_one_trial(tmp_path: Path, capsys) -> None:
    pytest.importorskip("matplotlib")
    from squeezelab.plots import trial_plot

    f = _trial(tmp_path / episode_name(0), 12.5)
    out = tmp_path / "trial.png"
    assert main(["plot", str(f), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC
    fig = trial_plot(f)
    assert len(fig.axes) == 3
    assert "σ = 12.5 Pa" in fig._suptitle.get_text()
    legend = [t.get_text() for t in fig.axes[-1].get_legend().get_texts()]
    assert any(t.startswith("fit: 1.20 g/s, RMSE 0.00 g") for t in legend), legend

    manual = _trial(tmp_path / "m" / episode_name(0), 40.0, agent="manual", gripper=False)
    assert len(trial_plot(manual).axes) == 2           # no gripper opening panel


def test_plot_command_bad_file_is_a_data_error(tmp_path: Path, capsys) -> None:
    f = tmp_path / "x.h5"
    f.write_text("nope")
    assert main(["plot", str(f), "--out", str(tmp_path / "x.png")]) == 1
    assert "not an HDF5 file" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_without_matplotlib_score_still_prints_and_says_how(tmp_path: Path, capsys, monkeypatch) -> None:
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)   # any import of these now fails
    ds = _dataset(tmp_path / "ds", [10.0, 20.0])
    png = tmp_path / "h.png"
    # the table is still printed, but the figure asked for is missing: exit 1, with the hint
    assert main(["score", str(ds), "--plot", str(png)]) == 1
    captured = capsys.readouterr()
    assert "Groups" in captured.out and "15.0 ± 7.1" in captured.out
    hint = [ln for ln in captured.err.splitlines() if "pip install 'squeezelab[plot]'" in ln]
    assert len(hint) == 1
    assert not png.exists()
    assert main(["plot", str(ds / episode_name(0)), "--out", str(png)]) == 1
    assert "pip install 'squeezelab[plot]'" in capsys.readouterr().err
