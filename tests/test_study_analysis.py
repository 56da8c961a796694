"""squeezelab.study_analysis: the rollout measures, the start classes, bad input, the section's text, the figure.

The trials are synthetic and written through the schema's own writer (EpisodeWriter); every
expected value is built into the trial (or computed by hand in a comment), never taken from the
code under test.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from fakes.trials import RATE, steps, write_trial
from squeezelab.episodes import STATE_DIM, EpisodeWriter, StepRecord, episode_name, read_episode
from squeezelab.scoring import score_trial
from squeezelab.study_analysis import (
    HEADING, analyse_rollouts, move_statistics, proportional_fit, reference_pressure, rollout_figure,
    rollout_section,
)

P_REST = 101_000.0
OFFSET = 1200.0
REF = P_REST + OFFSET          # the reference of an agent without a setpoint
W_MIN = 20.0
MAX_STEP = 0.6
CONFIG = {"safety": {"w_min_mm": W_MIN, "max_step_mm": MAX_STEP},
          "agents": {"pi": {"setpoint_offset_pa": OFFSET}}}


def write(path: Path, t: np.ndarray, p: np.ndarray, u: np.ndarray | None = None, *,
          width: np.ndarray | None = None, p_init: float = REF - 1000.0, setpoint: float = math.nan,
          agent: str = "teleop", complete: bool = True, config: dict | None = None) -> Path:
    """One trial through the real EpisodeWriter; steps with negative time are the squeeze to P_init."""
    attrs = {"sim": True, "agent": agent, "p_rest": P_REST, "p_init": p_init, "setpoint": setpoint,
             "bottle": 0, "trial": 0, "config": json.dumps(CONFIG if config is None else config)}
    gripper = u is not None
    if gripper and width is None:
        width = np.full(len(t), 50.0)
    w = EpisodeWriter(path, attrs, image_shape=None, with_gripper=gripper)
    for k in range(len(t)):
        qpos = np.concatenate(([width[k]], np.zeros(STATE_DIM - 1))).astype(np.float32) if gripper else None
        move = float(u[k]) if gripper else None
        w.append(StepRecord(
            t=float(t[k]), phase=0 if t[k] < 0 else 1, qpos=qpos, image=None, pressure=float(p[k]),
            ages=(0.0, 0.0, 0.0, 0.0), action=move, agent_action=move,
            command_width=float(width[k]) if gripper else None, tick=k, scheduled=float(t[k]),
            actual=float(t[k]), compute=0.001,
        ))
    w.finish("scale", complete)
    return w.wait()


# ---------------------------------------------------------------------------
# Synthetic datasets: a smooth policy and a jittery operator, low and high starts
# ---------------------------------------------------------------------------

GAIN = 0.3          # mm per kPa of error: both respond proportionally on average
TAU = 0.5           # s: the start decays as exp(-t / TAU)


def start_error(t: np.ndarray, start: str) -> np.ndarray:
    return (-1000.0 if start == "low" else 1000.0) * np.exp(-t / TAU)


def make_dataset(folder: Path, *, pressure_noise: float, move_noise: float, bump: float = 0.0,
                 seed: int = 0, agent: str = "teleop", n_low: int = 3, n_high: int = 3, gain: float = GAIN) -> Path:
    """Trials whose move is ``gain`` x error plus white move noise; ``bump`` Pa adds an overshoot at 3 s."""
    rng = np.random.default_rng(seed)
    t = steps(12.0)
    i = 0
    for start in ["low"] * n_low + ["high"] * n_high:
        direction = 1.0 if start == "low" else -1.0
        e = start_error(t, start) + direction * bump * np.exp(-(((t - 3.0) / 0.7) ** 2))
        e = e + pressure_noise * rng.standard_normal(len(t))
        u = gain * e / 1000.0 + move_noise * rng.standard_normal(len(t))
        write(folder / episode_name(i), t, REF + e, u, p_init=REF + e[0], agent=agent)
        i += 1
    return folder


@pytest.fixture(scope="module")
def smooth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("smooth") / "ds", pressure_noise=20.0, move_noise=0.001, seed=1,
                        agent="act")


@pytest.fixture(scope="module")
def jittery(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("jittery") / "ds", pressure_noise=80.0, move_noise=0.05, seed=2)


@pytest.fixture(scope="module")
def overshooting(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """As smooth, but each start overshoots its level by about 600 Pa around t = 3 s."""
    return make_dataset(tmp_path_factory.mktemp("overshoot") / "ds", pressure_noise=20.0, move_noise=0.001,
                        bump=600.0, seed=3)


# ---------------------------------------------------------------------------
# The small pieces
# ---------------------------------------------------------------------------


def test_move_statistics_known_sequences() -> None:
    # +1, -1, +1, ...: sd 1, every step changes by 2, the next move is the opposite: ac -1
    sd, dms, ac1 = move_statistics(np.tile([1.0, -1.0], 20))
    assert sd == pytest.approx(1.0) and dms == pytest.approx(2.0) and ac1 == pytest.approx(-1.0)
    # a ramp: steps of 0.1 mm change by 0.1 each, and consecutive moves are perfectly correlated
    sd, dms, ac1 = move_statistics(np.arange(30) * 0.1)
    assert dms == pytest.approx(0.1) and ac1 == pytest.approx(1.0)
    assert all(math.isnan(x) for x in move_statistics(np.array([1.0, 2.0])))


def test_proportional_fit_slope_and_r2() -> None:
    e = np.linspace(-1.0, 1.0, 41)                 # kPa
    slope, r2 = proportional_fit(e, 0.5 + 0.2 * e)
    assert slope == pytest.approx(0.2) and r2 == pytest.approx(1.0)
    # adding an orthogonal component of equal variance halves R²: e and sign-alternation are uncorrelated here
    alt = np.where(np.arange(41) % 2 == 0, 1.0, -1.0)
    alt = alt - alt.mean()
    alt = alt - e * (alt @ e) / (e @ e)            # exactly orthogonal to e
    noise = alt * np.std(0.2 * e) / np.std(alt)
    slope, r2 = proportional_fit(e, 0.2 * e + noise)
    assert slope == pytest.approx(0.2) and r2 == pytest.approx(0.5)
    assert math.isnan(proportional_fit(np.zeros(10), np.arange(10.0))[0])


def test_reference_is_the_setpoint_or_p_rest_plus_the_pi_offset() -> None:
    assert reference_pressure({"setpoint": 102_345.0, "p_rest": P_REST}) == 102_345.0
    assert reference_pressure({"setpoint": math.nan, "p_rest": P_REST, "config": json.dumps(CONFIG)}) == REF
    other = {"agents": {"pi": {"setpoint_offset_pa": 1500.0}}}
    assert reference_pressure({"setpoint": "null", "p_rest": P_REST, "config": json.dumps(other)}) == P_REST + 1500
    assert reference_pressure({"p_rest": P_REST, "config": "not json"}) == P_REST + 1200.0   # the paper's


# ---------------------------------------------------------------------------
# One trial's measures, as constructed
# ---------------------------------------------------------------------------


def test_start_class_reach_time_sigma_and_actions_of_one_trial(tmp_path: Path) -> None:
    t = steps(12.0)
    e = start_error(t, "low")
    u = GAIN * e / 1000.0
    width = np.where(t >= 9.0, W_MIN + 0.2, 40.0)            # at W_min from 9 s on
    u[(t >= 3.0) & (t < 4.0)] = -MAX_STEP                      # one second at the per-step limit
    f = write(tmp_path / episode_name(0), t, REF + e, u, width=width, p_init=REF - 1000.0)
    a = analyse_rollouts({"eval_teleop": tmp_path})
    (m,) = a.trials
    assert m.start == "low" and m.start_error_pa == pytest.approx(-1000.0)
    # |e| <= 50 once 1000 exp(-t/0.5) <= 50: t >= 0.5 ln 20 = 1.498 s, i.e. step 23 (1.533 s)
    assert m.reach_s == pytest.approx(23 / RATE)
    assert math.isnan(m.overshoot_pa)                          # never crosses the reference
    assert m.sigma_pa == pytest.approx(score_trial(f).sigma_pa)
    after = t >= 2.0
    assert m.bias_pa == pytest.approx(np.mean(e[after]))
    assert m.at_w_min == pytest.approx(np.mean(width[after] <= W_MIN + 0.5))
    assert m.at_step_limit == pytest.approx(np.mean(np.abs(u[after]) >= MAX_STEP - 1e-3))
    assert m.at_w_min == pytest.approx(46 / 151)               # steps 135..180 of the 151 after 2 s
    assert m.at_step_limit == pytest.approx(15 / 151)          # steps 45..59
    assert m.closing_mm_s == pytest.approx(-np.mean(u[after]) * RATE)


def test_overshoot_after_the_first_crossing_and_the_squeeze_is_not_regulation(tmp_path: Path) -> None:
    # squeeze to P_init at negative time (ignored), then -600 Pa rising to +200 at 2 s, back to 0 at 3 s
    t = np.concatenate((np.arange(-10, 0) / RATE, steps(10.0)))
    e = np.interp(t, [0.0, 2.0, 3.0, 10.0], [-600.0, 200.0, 0.0, 0.0])
    e[t < 0] = -3000.0
    f = write(tmp_path / episode_name(0), t, REF + e, np.zeros(len(t)), p_init=REF - 600.0)
    a = analyse_rollouts({"eval_pi": tmp_path})
    (m,) = a.trials
    assert m.start == "low"
    assert m.overshoot_pa == pytest.approx(200.0)
    # |e| <= 50 first when the ramp -600 + 400 t reaches -50: t = 1.375 s -> step 21 (1.4 s)
    assert m.reach_s == pytest.approx(21 / RATE)
    assert m.sigma_pa == pytest.approx(score_trial(f).sigma_pa)


def test_transient_share_is_the_part_of_sigma2_before_discard_plus_transient(tmp_path: Path) -> None:
    t = steps(12.0)
    only_early = np.where((t >= 2.0) & (t < 5.0), 100.0 * np.sin(t * 7.0), 0.0)
    p_late = np.where(t >= 5.0, 50.0 * np.where(np.arange(len(t)) % 2 == 0, 1.0, -1.0), 0.0)
    if np.sum(t >= 5.0) % 2:                 # an even count of ±50 keeps the window mean at 0
        p_late[-1] = 0.0
    write(tmp_path / episode_name(0), t, REF + only_early, np.zeros(len(t)), p_init=REF - 10.0)
    write(tmp_path / episode_name(1), t, REF + p_late, np.zeros(len(t)), p_init=REF - 10.0)
    a = analyse_rollouts({"eval_pi": tmp_path})
    early, late = a.trials
    # all of the first trial's deviations from its window mean lie before 5 s; the second's after
    dev = only_early[t >= 2.0] - only_early[t >= 2.0].mean()
    assert early.transient_share == pytest.approx(np.sum(dev[t[t >= 2.0] < 5.0] ** 2) / np.sum(dev ** 2))
    assert early.transient_share > 0.9
    assert late.transient_share == pytest.approx(0.0, abs=1e-12)


def test_a_rest_start_is_classified_by_its_early_peak(tmp_path: Path) -> None:
    # the operator starts from P_rest (P_init = P_rest) and squeezes: one peak above the reference, one below
    t = steps(10.0)
    for i, (peak, level) in enumerate(((800.0, -100.0), (-300.0, -400.0))):
        e = np.interp(t, [0.0, 1.0, 3.0, 10.0], [-OFFSET, peak, level, level])
        write(tmp_path / episode_name(i), t, REF + e, np.zeros(len(t)), p_init=P_REST)
    a = analyse_rollouts({"teleop": tmp_path})
    high, low = a.trials
    assert (high.start, low.start) == ("high", "low")
    assert high.start_error_pa == pytest.approx(800.0) and low.start_error_pa == pytest.approx(-300.0)
    # measured from the peak on (not on the way up): falling at 450 Pa/s from +800 at 1 s, the error is
    # 50 Pa at 1 + 750/450 = 2.667 s, step 40 of the grid (41 if rounding puts it a hair above 50)
    assert 40 / RATE - 1e-9 <= high.reach_s <= 41 / RATE + 1e-9


# ---------------------------------------------------------------------------
# Datasets: the jittery operator against the smooth policy
# ---------------------------------------------------------------------------


def test_jittery_operator_and_smooth_policy_come_out_as_constructed(smooth: Path, jittery: Path) -> None:
    a = analyse_rollouts({"teleop": jittery, "eval_teleop": smooth})
    op, pol = a.group("teleop"), a.group("eval_teleop")
    assert op.n == pol.n == 6
    for ds in ("teleop", "eval_teleop"):
        assert a.group(ds, "low").n == 3 and a.group(ds, "high").n == 3
        assert [t.start for t in a.trials_of(ds)] == ["low"] * 3 + ["high"] * 3
    # white move noise of 0.05 mm changes by about 0.05·√2 = 0.07 mm per step; the policy's by far less
    assert op.dmove_rms_mm == pytest.approx(0.05 * math.sqrt(2), rel=0.25)
    assert pol.dmove_rms_mm < 0.2 * op.dmove_rms_mm
    # the same average response (0.3 mm/kPa) in both; it explains most of the policy's moves only
    assert pol.slope_mm_kpa == pytest.approx(GAIN, rel=0.1)
    assert op.slope_mm_kpa == pytest.approx(GAIN, rel=0.5)
    assert pol.r2 > 0.8 > 0.4 > op.r2
    assert op.sigma_pa == pytest.approx(80.0, rel=0.15) and pol.sigma_pa == pytest.approx(20.0, rel=0.25)
    assert abs(op.move_ac1) < 0.3
    assert op.at_w_min == 0.0 and op.at_step_limit == 0.0


def test_missing_and_empty_folders_give_no_trials_rows(tmp_path: Path, smooth: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    a = analyse_rollouts({"teleop": empty, "eval_teleop": smooth, "eval_pi": tmp_path / "nowhere"})
    assert a.datasets[:4] == ["pi", "teleop", "eval_pi", "eval_teleop"]
    for ds in ("pi", "teleop", "eval_pi"):
        assert all(a.group(ds, s).n == 0 for s in ("low", "high", "all"))
    text = rollout_section(a)
    assert text.startswith(HEADING)
    for name in ("PI", "Teleop", "Π_PI"):
        assert f"| {name} | all | 0 | no trials |" in text
    assert "No explanation: no trials of Teleop" in text
    # nothing at all
    text = rollout_section(analyse_rollouts({}))
    assert text.count("| no trials |") == 2 * 4 * 3 and "No explanation" in text


def test_bad_files_are_counted_not_raised(tmp_path: Path) -> None:
    t = steps(8.0)
    e = start_error(t, "high")
    write(tmp_path / episode_name(0), t, REF + e, GAIN * e / 1000.0, p_init=REF + 1000.0)
    (tmp_path / episode_name(1)).write_text("not a trial\n")
    write(tmp_path / episode_name(2), t, REF + e, GAIN * e / 1000.0, p_init=REF + 1000.0, complete=False)
    write(tmp_path / episode_name(3), t, REF + e, None)                       # manual: no actions
    write_trial(tmp_path / episode_name(4), np.arange(20) / RATE, np.full(20, REF))   # 1.27 s: too short
    (tmp_path / ".episode_0005.hdf5.partial").write_bytes(b"half")
    a = analyse_rollouts({"eval_pi": tmp_path})
    assert a.group("eval_pi").n == 1 and a.group("eval_pi", "high").n == 1
    assert a.skipped["eval_pi"] == {"incomplete": 2, "too short": 1, "unreadable": 1, "no actions": 1}
    text = rollout_section(a)
    assert "Π_PI: 2 incomplete, 1 too short, 1 unreadable, 1 no actions" in text
    assert read_episode(tmp_path / episode_name(0)).complete      # the inputs are left as they were


# ---------------------------------------------------------------------------
# The section: every claim follows the numbers
# ---------------------------------------------------------------------------


def _conclusion(text: str) -> str:
    (line,) = [ln for ln in text.splitlines() if ln.startswith("**Conclusion:**")]
    return line


def test_section_says_the_smooth_policy_is_better_and_why(smooth: Path, jittery: Path) -> None:
    text = rollout_section(analyse_rollouts({"teleop": jittery, "eval_teleop": smooth}))
    assert text.startswith(HEADING + "\n")
    assert "| Teleop | low | 3 |" in text and "| Π_Teleop | high | 3 |" in text
    assert "better than them" in text
    assert "(smoother)" in text
    concl = _conclusion(text)
    assert "steady part" in concl and "reaction noise" in concl
    assert "Definitions." in text and "±50 Pa" not in text and "|e| ≤ 50 Pa" in text


def test_swapping_the_datasets_flips_the_comparison(smooth: Path, jittery: Path) -> None:
    text = rollout_section(analyse_rollouts({"teleop": smooth, "eval_teleop": jittery}))
    assert "worse than them" in text and "better than them" not in text
    assert "(more jittery)" in text
    concl = _conclusion(text)
    assert "worse than its demonstrations" in concl and "rest of the trial" in concl


def test_a_start_transient_difference_is_named_as_such(smooth: Path, overshooting: Path) -> None:
    a = analyse_rollouts({"teleop": overshooting, "eval_teleop": smooth})
    op, pol = a.group("teleop"), a.group("eval_teleop")
    assert op.overshoot_own_pa > pol.overshoot_own_pa + 300
    assert op.transient_variance - pol.transient_variance > op.steady_variance - pol.steady_variance
    concl = _conclusion(rollout_section(a))
    assert "start transient" in concl and "overshoots less" in concl


def test_the_mix_of_starts_is_reported_and_adjusted_for(tmp_path: Path, jittery: Path) -> None:
    # one high start in six for the policy, three in six for the operator
    pol = make_dataset(tmp_path / "pol", pressure_noise=20.0, move_noise=0.001, seed=4, n_low=5, n_high=1)
    a = analyse_rollouts({"teleop": jittery, "eval_teleop": pol})
    assert a.group("eval_teleop", "high").n == 1 and a.group("eval_teleop", "low").n == 5
    text = rollout_section(a)
    assert "High starts are 17 % of Π_Teleop's trials and 50 % of Teleop's" in text
    lo, hi = a.group("eval_teleop", "low").sigma_pa, a.group("eval_teleop", "high").sigma_pa
    assert f"would be {0.5 * lo + 0.5 * hi:.0f} Pa" in text
    # a policy with no high start at all cannot be re-weighted
    only_low = make_dataset(tmp_path / "low", pressure_noise=20.0, move_noise=0.001, seed=5, n_low=4, n_high=0)
    text = rollout_section(analyse_rollouts({"teleop": jittery, "eval_teleop": only_low}))
    assert "| Π_Teleop | high | 0 | no trials |" in text
    assert "From high starts there is nothing to compare" in text and "cannot be adjusted for" in text


def test_the_teacher_comparison_appears_only_with_both_datasets(smooth: Path, jittery: Path) -> None:
    both = rollout_section(analyse_rollouts({"pi": jittery, "eval_pi": smooth, "teleop": jittery,
                                             "eval_teleop": smooth}))
    assert "For comparison, Π_PI against PI" in both and "(smoother)" in both
    assert "For comparison" not in rollout_section(analyse_rollouts({"teleop": jittery, "eval_teleop": smooth}))


def test_a_different_average_response_is_not_called_a_copy(tmp_path: Path, jittery: Path) -> None:
    stiff = make_dataset(tmp_path / "stiff", pressure_noise=20.0, move_noise=0.001, seed=6, gain=3 * GAIN)
    a = analyse_rollouts({"teleop": jittery, "eval_teleop": stiff})
    assert a.group("eval_teleop").slope_mm_kpa == pytest.approx(3 * GAIN, rel=0.1)
    concl = _conclusion(rollout_section(a))
    assert "average response differs" in concl and "reproduces" not in concl


def test_a_part_that_works_against_the_gap_is_named(tmp_path: Path, jittery: Path) -> None:
    # a quiet policy (20 Pa) with a 250 Pa overshoot at 3 s: more σ² in the transient, much less after it
    pol = make_dataset(tmp_path / "pol", pressure_noise=20.0, move_noise=0.001, bump=250.0, seed=7)
    a = analyse_rollouts({"teleop": jittery, "eval_teleop": pol})
    op, p = a.group("teleop"), a.group("eval_teleop")
    assert p.transient_variance > op.transient_variance and p.steady_variance < op.steady_variance
    assert "the start transient works against the gap" in rollout_section(a)


def test_equal_datasets_need_no_explanation(smooth: Path) -> None:
    concl = _conclusion(rollout_section(analyse_rollouts({"teleop": smooth, "eval_teleop": smooth})))
    assert "no difference that needs explaining" in concl


# ---------------------------------------------------------------------------
# The figure
# ---------------------------------------------------------------------------


def test_figure_is_written(tmp_path: Path, smooth: Path, jittery: Path) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "fig" / "rollouts.png"
    assert rollout_figure(analyse_rollouts({"teleop": jittery, "eval_teleop": smooth}), out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert rollout_figure(analyse_rollouts({}), tmp_path / "empty.png")      # no trials: empty axes, no crash


def test_figure_without_matplotlib_writes_nothing(tmp_path: Path, smooth: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)
    out = tmp_path / "rollouts.png"
    assert rollout_figure(analyse_rollouts({"eval_teleop": smooth}), out) is False
    assert not out.exists()
