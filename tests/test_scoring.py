"""squeezelab.scoring: σ, the window, the bins, the Gaussian and empirical comparisons, bad input.

Every expected value here is computed by hand (in the comments) or by an
independent brute-force count, never taken from the code under test.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from fakes.trials import RATE, steps, write_trial
from squeezelab.episodes import PRESSURE, episode_name
from squeezelab.scoring import (
    LeftOut, TrialScore, auc_better, average_ranks, bootstrap_auc, build_report, find_trials,
    gaussian_p_better, group_key, histogram, normal_cdf, reference_key, score_paths, score_trial,
)


# ---------------------------------------------------------------------------
# One trial
# ---------------------------------------------------------------------------


def test_sigma_is_the_std_after_the_discard_window(tmp_path: Path) -> None:
    t = np.arange(150) / RATE            # 0 .. 9.93 s; samples 30 .. 149 (120 of them) are at t >= 2 s
    p = np.full(len(t), 105_000.0)       # a huge transient before 2 s ...
    after = t >= 2.0
    assert after.sum() == 120
    # ... then +50 and -50 Pa alternating, 60 of each: the population std is exactly 50 Pa
    p[after] = 101_000.0 + 50.0 * np.where(np.arange(120) % 2 == 0, 1.0, -1.0)
    r = score_trial(write_trial(tmp_path / episode_name(0), t, p))
    assert isinstance(r, TrialScore)
    assert r.sigma_pa == pytest.approx(50.0, abs=1e-9)
    assert r.samples == after.sum()
    assert r.duration_s == pytest.approx(149 / RATE)
    assert r.stop_reason == "scale"


def test_discard_window_is_a_parameter(tmp_path: Path) -> None:
    # Hand-computable: t = 0, 1, 2, 3, 4 s with pressures 10, 20, 1, 2, 3 (Pa above 100 kPa).
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    p = 100_000.0 + np.array([10.0, 20.0, 1.0, 2.0, 3.0])
    f = write_trial(tmp_path / episode_name(0), t, p)
    # discard 2 s: {1, 2, 3}: mean 2, variance (1 + 0 + 1)/3 -> sqrt(2/3)
    assert score_trial(f, 2.0).sigma_pa == pytest.approx(math.sqrt(2.0 / 3.0))
    # discard 0: {10, 20, 1, 2, 3}: mean 7.2, squared deviations 7.84 + 163.84 + 38.44 + 27.04 + 17.64 = 254.8
    assert score_trial(f, 0.0).sigma_pa == pytest.approx(math.sqrt(254.8 / 5))
    # discard 3: {2, 3}: population std 0.5
    assert score_trial(f, 3.0).sigma_pa == pytest.approx(0.5)
    # discard 4: one sample left: too short
    r = score_trial(f, 4.0)
    assert isinstance(r, LeftOut) and r.reason == "too short"


def test_flow_and_rmse_use_the_same_window(tmp_path: Path) -> None:
    t = steps(10.0)
    p = 101_000.0 + np.sin(t)
    st = np.arange(0.0, 10.0, 1 / 3.5)
    # nothing on the scale for 2 s, then exactly 1.5 g/s: the fit over t >= 2 is exact
    sw = np.where(st < 2.0, 0.0, 1.5 * (st - 2.0) + 0.2)
    r = score_trial(write_trial(tmp_path / episode_name(0), t, p, scale_time=st, scale_weight=sw))
    assert r.flow_g_s == pytest.approx(1.5)
    assert r.rmse_g == pytest.approx(0.0, abs=1e-9)
    assert r.scale_readings == int((st >= 2.0).sum())
    # without the discard the flat start bends the line: slope and RMSE both change
    r0 = score_trial(tmp_path / episode_name(0), 0.0)
    assert r0.flow_g_s < 1.5 - 0.05 and r0.rmse_g > 0.1


def test_no_scale_readings_still_scores(tmp_path: Path) -> None:
    t = steps(5.0)
    r = score_trial(write_trial(tmp_path / episode_name(0), t, 101_000.0 + t, agent="manual", gripper=False))
    assert isinstance(r, TrialScore)
    assert math.isnan(r.flow_g_s) and math.isnan(r.rmse_g) and r.scale_readings == 0
    assert r.agent == "manual"


# ---------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------


def test_incomplete_and_too_short_are_left_out_with_reasons(tmp_path: Path) -> None:
    t = steps(6.0)
    inc = score_trial(write_trial(tmp_path / episode_name(0), t, 101_000.0 + t, complete=False,
                                  stop_reason="interrupted"))
    assert isinstance(inc, LeftOut) and inc.reason == "incomplete" and "interrupted" in inc.detail
    assert inc.agent == "pi"
    t_short = np.arange(29) / RATE       # ends at 28/15 = 1.87 s, before the window opens
    short = score_trial(write_trial(tmp_path / episode_name(1), t_short, 101_000.0 + t_short))
    assert isinstance(short, LeftOut) and short.reason == "too short"
    assert "0 sample" in short.detail and "1.87 s" in short.detail


def test_unreadable_files_are_left_out_with_reasons(tmp_path: Path) -> None:
    t = steps(6.0)
    good = write_trial(tmp_path / episode_name(0), t, 101_000.0 + t)
    text = tmp_path / episode_name(1)
    text.write_text("time,pressure\n0,101000\n")
    trunc = tmp_path / episode_name(2)
    data = good.read_bytes()
    trunc.write_bytes(data[: len(data) // 3])
    missing = tmp_path / episode_name(3)
    missing.write_bytes(data)
    with h5py.File(missing, "a") as f:
        del f[PRESSURE]
    empty = tmp_path / episode_name(4)
    empty.write_bytes(b"")
    nan = write_trial(tmp_path / episode_name(5), t, np.full(len(t), np.nan))

    reasons = {}
    for f in (text, trunc, missing, empty, nan):
        r = score_trial(f)
        assert isinstance(r, LeftOut), f
        assert r.path == str(f)
        reasons[f.name] = (r.reason, r.detail)
    assert all(reason == "unreadable" for reason, _ in reasons.values())
    assert "HDF5" in reasons[text.name][1] or "signature" in reasons[text.name][1]
    assert "truncated" in reasons[trunc.name][1]
    assert f"missing /{PRESSURE}" in reasons[missing.name][1]
    assert "finite" in reasons[nan.name][1]
    assert isinstance(score_trial(good), TrialScore)


def test_find_trials_reports_empty_and_missing_inputs(tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    ds.mkdir()
    write_trial(ds / episode_name(0), steps(4.0), 101_000.0 + steps(4.0))
    (ds / ".episode_0001.hdf5.partial").write_bytes(b"\x89HDF")
    (ds / "notes.txt").write_text("not a trial")
    empty = tmp_path / "empty"
    empty.mkdir()
    files, left, problems = find_trials([ds, empty, tmp_path / "nowhere", ds / episode_name(0)])
    assert [f.name for f, _ in files] == [episode_name(0)]        # the file given twice counts once
    assert [(x.reason, Path(x.path).name) for x in left] == [("incomplete", ".episode_0001.hdf5.partial")]
    assert {Path(p.path).name: p.reason for p in problems} == {
        "empty": "no trial files (episode_*.hdf5) in this folder",
        "nowhere": "no such file or folder",
    }


def test_score_paths_never_writes_to_its_inputs(tmp_path: Path) -> None:
    f = write_trial(tmp_path / episode_name(0), steps(5.0), 101_000.0 + steps(5.0))
    before = (f.read_bytes(), f.stat().st_mtime_ns)
    f.chmod(0o444)                        # read-only: scoring must still work
    try:
        rep = score_paths([tmp_path])
    finally:
        f.chmod(0o644)
    assert len(rep.trials) == 1
    assert (f.read_bytes(), f.stat().st_mtime_ns) == before


# ---------------------------------------------------------------------------
# Histogram bins
# ---------------------------------------------------------------------------


def test_histogram_25_pa_bins_and_the_over_400_bin() -> None:
    edges, counts = histogram([0.0, 24.99, 25.0, 49.9, 399.9, 400.0, 400.01, 1000.0, 5000.0, math.nan])
    assert len(edges) == 17 and edges[0] == 0 and edges[-1] == 400 and np.all(np.diff(edges) == 25)
    assert len(counts) == 17                      # 16 regular bins + the > 400 bin
    expected = np.zeros(17, int)
    expected[0] = 2      # 0, 24.99
    expected[1] = 2      # 25, 49.9
    expected[15] = 2     # 399.9 and 400 (the last regular bin is closed)
    expected[16] = 3     # 400.01, 1000, 5000; NaN is not counted
    assert counts.tolist() == expected.tolist()


def test_histogram_refuses_bad_bins_and_negative_scores() -> None:
    with pytest.raises(ValueError):
        histogram([1.0], width=30.0, cap=400.0)
    with pytest.raises(ValueError):
        histogram([-1.0])


# ---------------------------------------------------------------------------
# Probabilities
# ---------------------------------------------------------------------------


def test_normal_cdf_known_values() -> None:
    assert normal_cdf(0.0) == 0.5
    assert normal_cdf(1.959964) == pytest.approx(0.975, abs=1e-6)
    assert normal_cdf(-1.0) == pytest.approx(0.158655, abs=1e-6)


def test_gaussian_probability_gives_the_papers_78_percent() -> None:
    # Π_PI (93, 30) vs Π_Teleop (144, 56): z = 51 / sqrt(30² + 56²) = 51 / 63.5295 = 0.80278,
    # Φ(0.80278) = 0.78895 (tables: Φ(0.80) = 0.78814, Φ(0.81) = 0.79103); the paper writes 78 %.
    p = gaussian_p_better(93.0, 30.0, 144.0, 56.0)
    assert p == pytest.approx(0.78895, abs=5e-5)
    assert math.floor(100 * p) == 78
    assert gaussian_p_better(144.0, 56.0, 93.0, 30.0) == pytest.approx(1 - p)


def test_gaussian_probability_edge_cases() -> None:
    assert gaussian_p_better(1.0, 0.0, 2.0, 0.0) == 1.0
    assert gaussian_p_better(2.0, 0.0, 2.0, 0.0) == 0.5
    assert gaussian_p_better(3.0, 0.0, 2.0, 0.0) == 0.0
    assert math.isnan(gaussian_p_better(1.0, math.nan, 2.0, 1.0))


def test_average_ranks_with_ties() -> None:
    assert average_ranks(np.array([10.0, 20.0, 20.0, 5.0, 20.0])).tolist() == [2.0, 4.0, 4.0, 1.0, 4.0]


def test_auc_known_answers() -> None:
    assert auc_better([1, 2, 3], [4, 5, 6]) == 1.0
    assert auc_better([4, 5, 6], [1, 2, 3]) == 0.0
    # pairs with a < b: 1 < {2, 4, 6}, 3 < {4, 6}, 5 < {6}: 6 of 9
    assert auc_better([1, 3, 5], [2, 4, 6]) == pytest.approx(6 / 9)
    # 1 < 2, 1 < 3, 2 = 2 (half), 2 < 3: 3.5 of 4
    assert auc_better([1, 2], [2, 3]) == pytest.approx(3.5 / 4)
    assert auc_better([7, 7], [7, 7, 7]) == 0.5


def test_auc_matches_a_brute_force_pair_count() -> None:
    rng = np.random.default_rng(3)
    a = rng.integers(0, 20, 37).astype(float)    # many ties
    b = rng.integers(5, 25, 23).astype(float)
    brute = sum(1.0 if x < y else 0.5 if x == y else 0.0 for x, y in itertools.product(a, b)) / (37 * 23)
    assert auc_better(a, b) == pytest.approx(brute, abs=1e-12)


def test_bootstrap_interval_is_seeded_and_sensible() -> None:
    rng = np.random.default_rng(7)
    a = rng.normal(93, 30, 32)
    b = rng.normal(144, 56, 32)
    auc = auc_better(a, b)
    lo, hi = bootstrap_auc(a, b, reps=2000, seed=0)
    assert (lo, hi) == bootstrap_auc(a, b, reps=2000, seed=0)       # deterministic
    assert (lo, hi) != bootstrap_auc(a, b, reps=2000, seed=1)
    assert 0.0 <= lo < auc < hi <= 1.0
    assert 0.1 < hi - lo < 0.5              # ~ ±2 standard errors of an AUC from 32 + 32 trials
    # separated groups: every resample is separated too
    assert bootstrap_auc([1, 2, 3], [10, 11, 12], reps=500) == (1.0, 1.0)


def test_bootstrap_matrix_and_loop_paths_agree_in_distribution() -> None:
    rng = np.random.default_rng(11)
    a = rng.normal(0, 1, 40)
    b = rng.normal(0.8, 1, 40)
    m = bootstrap_auc(a, b, reps=4000, seed=2)
    loop = bootstrap_auc(a, b, reps=4000, seed=2, matrix_pairs_max=0)
    # different random draws, same estimator: intervals agree to Monte-Carlo error
    assert m[0] == pytest.approx(loop[0], abs=0.02) and m[1] == pytest.approx(loop[1], abs=0.02)


# ---------------------------------------------------------------------------
# Groups, pairing, the report
# ---------------------------------------------------------------------------


def _score(agent: str, sigma_pa: float, dataset: str = "ds", trained_on: str | None = None, i: int = 0) -> TrialScore:
    return TrialScore(path=f"{dataset}/{episode_name(i)}", dataset=dataset, agent=agent, trained_on=trained_on,
                      trial=i, bottle=0, sigma_pa=sigma_pa, samples=100, flow_g_s=1.0, rmse_g=0.1,
                      scale_readings=30, duration_s=12.0, stop_reason="scale")


def test_group_and_reference_rules() -> None:
    assert group_key("act", "pi", "d", "agent") == "act:pi"
    assert group_key("act", None, "d", "agent") == "act"
    assert group_key("act", "pi", "d", "dataset") == "d"
    assert reference_key("manual", None) == "manual"
    assert reference_key("act", "teleop") == "act:teleop"
    assert reference_key("act", None) is None
    assert reference_key("constant", None) is None
    assert reference_key("diffusion", "pi") is None


def test_report_groups_pairs_and_beats_best() -> None:
    teleop = [80.0, 100.0, 120.0, 140.0, 160.0]          # mean 120, sd sqrt(1000) = 31.62
    manual = [110.0, 200.0, 300.0]                       # best 110: teleop 80 and 100 beat it (2 of 5)
    trials = [_score("teleop", s, i=i) for i, s in enumerate(teleop)]
    trials += [_score("manual", s, i=10 + i) for i, s in enumerate(manual)]
    left = [LeftOut("ds/x.hdf5", "ds", "incomplete", "complete = False", "manual"),
            LeftOut("ds/y.hdf5", "ds", "unreadable", "not an HDF5 file")]
    rep = build_report(trials, left, by="agent", reference="paper", reps=500)
    g = {x.key: x for x in rep.groups}
    assert [x.key for x in rep.groups] == ["manual", "teleop"]          # the paper's order
    assert g["teleop"].n == 5 and g["teleop"].mean == pytest.approx(120.0)
    assert g["teleop"].sd == pytest.approx(math.sqrt(1000.0))
    assert (g["teleop"].min, g["teleop"].median, g["teleop"].max) == (80.0, 120.0, 160.0)
    assert g["teleop"].best_path == "ds/episode_0000.hdf5"
    assert g["manual"].left_out == {"incomplete": 1, "too short": 0, "unreadable": 0}
    assert g["manual"].paper is not None and g["manual"].paper.best == 105.0 and g["manual"].paper.n == 34
    assert g["teleop"].paper.mean == 126.0 and g["teleop"].paper.sd == 58.0

    (pair,) = rep.pairs
    assert (pair.a, pair.b) == ("teleop", "manual")                     # A: the lower mean
    mm = np.mean(manual)
    sm = np.std(manual, ddof=1)
    assert pair.gaussian_p == pytest.approx(normal_cdf((mm - 120.0) / math.hypot(math.sqrt(1000.0), sm)))
    # pairs teleop < manual: 80, 100 < all 3 (6); 120, 140, 160 < 200, 300 (6): 12 of 15
    assert pair.auc == pytest.approx(12 / 15)
    assert pair.auc_lo <= pair.auc <= pair.auc_hi

    beats = {(b.group, b.other): b for b in rep.beats_best}
    assert (beats[("teleop", "manual")].count, beats[("teleop", "manual")].share) == (2, 0.4)
    assert beats[("teleop", "manual")].paper_share == 0.40
    assert beats[("manual", "teleop")].count == 0                       # nothing below 80
    # 80 -> [75, 100); 100, 120 -> [100, 125); 140 -> [125, 150); 160 -> [150, 175)
    assert rep.histograms["teleop"] == [0, 0, 0, 1, 2, 1, 1] + [0] * 10
    # manual: 110 -> [100, 125), 200 -> [200, 225), 300 -> [300, 325)
    assert rep.histograms["manual"] == [0, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 0]


def test_paper_pair_figure_and_dataset_grouping() -> None:
    trials = [_score("act", s, "runs/pi_eval", "pi", i) for i, s in enumerate([60.0, 90.0, 120.0])]
    trials += [_score("act", s, "runs/tel_eval", "teleop", i) for i, s in enumerate([100.0, 150.0, 200.0])]
    rep = build_report(trials, by="dataset", reference="paper", reps=200)
    assert [g.key for g in rep.groups] == ["runs/pi_eval", "runs/tel_eval"]
    assert [g.reference for g in rep.groups] == ["act:pi", "act:teleop"]
    (pair,) = rep.pairs
    assert pair.a == "runs/pi_eval" and pair.paper_p == 0.78
    # a dataset mixing two paper datasets matches none
    mixed = build_report([_score("pi", 30.0, "m"), _score("teleop", 130.0, "m", i=1)], by="dataset", reference="paper")
    assert mixed.groups[0].reference is None and mixed.groups[0].paper is None


def test_report_without_reference_has_no_paper_figures() -> None:
    rep = build_report([_score("pi", 30.0), _score("pi", 40.0, i=1), _score("teleop", 120.0, i=2)], reps=200)
    assert all(g.paper is None for g in rep.groups)
    assert all(p.paper_p is None for p in rep.pairs)
    d = rep.to_dict()
    sd = {g["key"]: g["sd"] for g in d["groups"]}
    assert d["paper"] is None and sd["teleop"] is None                      # one teleop trial: sd undefined
    assert sd["pi"] == pytest.approx(math.sqrt(50.0))                        # 30, 40: ddof = 1


def test_single_trial_group_has_no_gaussian_but_has_auc() -> None:
    rep = build_report([_score("pi", 30.0), _score("pi", 40.0, i=1), _score("teleop", 120.0, i=2)], reps=200)
    (pair,) = rep.pairs
    assert math.isnan(pair.gaussian_p) and pair.auc == 1.0


def test_seeds_auc_pools_seeds_and_widens_with_seed_spread():
    from squeezelab.scoring import auc_better, bootstrap_auc, seeds_auc

    rng = np.random.default_rng(3)
    a = rng.normal(50, 10, 30)
    b = rng.normal(70, 10, 30)
    # one seed: the estimate is the AUC, the interval close to the plain bootstrap's
    est, lo, hi = seeds_auc([(a, b)], reps=4000)
    assert est == pytest.approx(auc_better(a, b))
    blo, bhi = bootstrap_auc(a, b, reps=4000)
    assert lo == pytest.approx(blo, abs=0.03) and hi == pytest.approx(bhi, abs=0.03)
    # three seeds that agree vs three that disagree, same pooled trials: the estimate is the mean of
    # the per-seed AUCs, and disagreement between seeds widens the interval
    agree = [(a[i::3], b[i::3]) for i in range(3)]
    flipped = [(a[0::3], b[0::3]), (b[1::3], a[1::3]), (a[2::3], b[2::3])]
    e1, lo1, hi1 = seeds_auc(agree, reps=4000)
    e2, lo2, hi2 = seeds_auc(flipped, reps=4000)
    assert e1 == pytest.approx(np.mean([auc_better(x, y) for x, y in agree]))
    assert e2 == pytest.approx(np.mean([auc_better(x, y) for x, y in flipped]))
    assert hi2 - lo2 > 2 * (hi1 - lo1)
    assert lo1 <= e1 <= hi1 and lo2 <= e2 <= hi2
    # a seed without trials of one side gives NaNs, not a number
    assert all(np.isnan(seeds_auc([(a, b), ([], b)])))
