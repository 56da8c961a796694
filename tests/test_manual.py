"""Manual trials: the protocol's states, the trial files (pressure only, at the sensor's
rate), empty detection, the rig of just the pressure sensor, and the simulated people."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from squeezelab.cli import main
from squeezelab.clock import VirtualClock
from squeezelab.config import load_config
from squeezelab.dataset import Dataset
from squeezelab.devices import DeviceError, Instruction
from squeezelab.episodes import (
    ACTION, AGENT_ACTION, BOTTLE_PRESSURE, BOTTLE_TIME, COMMAND_WIDTH, IMAGES, PRESSURE, QPOS,
    REQUIRED_ATTRS, TIME, TRIGGER, read_manifest,
)
from squeezelab.loop import RunControl
from squeezelab.protocols.manual import ManualProtocol, ManualState
from squeezelab.session import run_manual
from squeezelab.rig import build_rig
from squeezelab.scoring import TrialScore, score_trial
from squeezelab.sim.hand import HandModel, SimHand

S = ManualState


def _cfg(fill_g: float = 80.0, **sets: object):
    """The simulated rig with a small filling: two or three trials empty the bottle."""
    items = [f"sim.bottle.fill_g={fill_g}", "sim.bottle.fill_jitter_g=0"] + [f"{k}={v}" for k, v in sets.items()]
    return load_config(None, sets=items)


def _run(cfg, out: Path, people: int = 1, trials: int | None = None):
    persons: list[SimHand] = []

    def setup(rig) -> None:
        assert isinstance(rig.hand, SimHand)      # the rig's hand driver is who squeezes
        persons.append(rig.hand)

    outcome = asyncio.run(run_manual(cfg, out, people=people, trials=trials, live=False, setup=setup))
    return outcome, persons[0]


@pytest.fixture(scope="module")
def one_person(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("manual")
    outcome, person = _run(_cfg(), out)
    return out, outcome, person


# ---------------------------------------------------------------------------
# The state machine
# ---------------------------------------------------------------------------


def test_states_in_order_until_the_bottle_is_empty(one_person) -> None:
    _, outcome, person = one_person
    trace = outcome.trace
    n = len(outcome.status.results)
    assert n >= 2
    trial = [S.PROMPT, S.RECORD, S.FINISH_TRIAL, S.UPRIGHT, S.EQUALISE, S.INVERT, S.SETTLE, S.EMPTY_CHECK]
    expected = ([S.NEW_PERSON, S.GREET, S.UPRIGHT, S.EQUALISE, S.INVERT, S.SETTLE, S.EMPTY_CHECK]
                + trial * n + [S.EMPTY, S.DONE])
    assert trace == expected
    # What the person was told, in order (the simulated person acts on each kind).
    assert person.told == ["person"] + ["upright", "invert", "squeeze"] * n + ["upright", "invert", "empty"]
    assert outcome.status.bottles_done == 1 and not outcome.interrupted


def test_empty_detection_by_pressure(one_person) -> None:
    out, outcome, person = one_person
    world = person.engine.world
    thr = load_config(None).protocol.empty_threshold_pa
    # Every trial started from a bottle whose inverted reading still showed the liquid's head ...
    for r in outcome.status.results:
        with h5py.File(r.file, "r") as f:
            assert f.attrs["p_rest"] - f.attrs["p_upright"] >= thr
    # ... and the run stopped once it did not: little free liquid is left (a head of < threshold).
    head_left = world._head_k * world.free_liquid_ml
    assert head_left < thr
    assert world.free_liquid_ml < 0.5 * (80.0 - load_config(None).sim.bottle.residual_g)


def test_empty_check_transition() -> None:
    cfg = load_config(None)
    clock = VirtualClock()
    rig = build_rig(cfg, clock, kinds=("pressure", "hand"))
    proto = ManualProtocol(cfg, rig, _agent(cfg), Dataset(Path("/nonexistent-never-written")), people=1, trials=None,
                           control=RunControl(), seed=0)
    thr = cfg.protocol.empty_threshold_pa
    for inverted, expected in ((101_325 + thr + 50, S.PROMPT), (101_325 + thr - 50, S.EMPTY),
                               (math.nan, S.EMPTY)):
        proto.p_upright, proto.p_inverted = 101_325.0, inverted
        assert asyncio.run(proto.empty_check()) is expected


def _agent(cfg):
    from squeezelab.agents.registry import make_agent
    return make_agent("manual", cfg)


def test_trial_cap_and_release(tmp_path: Path) -> None:
    outcome, person = _run(_cfg(fill_g=262.0), tmp_path, trials=1)
    assert len(outcome.status.results) == 1
    assert outcome.trace[-2:] == [S.FINISH_TRIAL, S.DONE]
    assert person.told[-1] == "release"
    assert person.hand.state == "relaxed"


def test_a_real_person_is_prompted_in_words(tmp_path: Path) -> None:
    """With the person driver (``rig.hand.driver = "person"``) nobody simulated turns the
    bottle: it stays upright, reads 'empty' at once, and the person only ever saw text prompts."""
    from squeezelab.drivers.person import PersonHand

    cfg = _cfg(**{"rig.hand.driver": "person", "rig.clock": "realtime", "protocol.settle_s": 0.05,
                  "protocol.equalise_s": 0.05, "protocol.average_s": 0.05})
    asked: list[str] = []

    def setup(rig) -> None:
        assert isinstance(rig.hand, PersonHand) and rig.engine is not None      # the bottle is still simulated
        rig.hand.ask = lambda text: asked.append(text) or ""

    outcome = asyncio.run(run_manual(cfg, tmp_path, people=1, live=False, setup=setup))
    assert outcome.status.results == []
    assert outcome.trace[-2:] == [S.EMPTY, S.DONE]
    assert len(asked) == 4 and all(isinstance(a, str) and "press Enter" in a for a in asked)
    assert "Person 1 of 1" in asked[0] and "upside down" in asked[2] and "empty" in asked[3]


def test_instruction_is_text_and_data() -> None:
    """An Instruction is data with a text for a person -- not a string carrying attributes."""
    i = Instruction(kind="squeeze", text="Squeeze for 10 s", person=2, trial=7, trial_in_bottle=3, duration_s=10.0)
    assert not isinstance(i, str) and i.text == "Squeeze for 10 s"
    assert (i.kind, i.person, i.trial, i.trial_in_bottle, i.duration_s) == ("squeeze", 2, 7, 3, 10.0)


def test_the_simulated_hand_reads_the_instruction_fields() -> None:
    cfg = load_config(None)
    rig = build_rig(cfg, VirtualClock(), kinds=("pressure", "hand"))
    hand = rig.hand
    assert isinstance(hand, SimHand)
    asyncio.run(hand.instruct(Instruction(kind="person", text="", person=3)))
    assert hand.hand.person is not None and hand.hand.person.index == 3
    asyncio.run(hand.instruct(Instruction(kind="squeeze", text="", person=3, trial_in_bottle=4)))
    assert hand.hand.trial_in_bottle == 4 and hand.hand.state == "react" and hand.told == ["person", "squeeze"]


# ---------------------------------------------------------------------------
# The trial files
# ---------------------------------------------------------------------------


def test_files_hold_only_the_bottle_at_its_own_rate(one_person) -> None:
    out, outcome, _ = one_person
    cfg = load_config(None)
    for r in outcome.status.results:
        assert r.complete and r.stop_reason == "timeout"
        with h5py.File(r.file, "r") as f:
            for name in (QPOS, ACTION, AGENT_ACTION, COMMAND_WIDTH, IMAGES, TRIGGER):
                assert name not in f, name
            for a in REQUIRED_ATTRS:
                assert a in f.attrs, a
            assert f.attrs["agent"] == "manual" and int(f.attrs["person"]) == 0
            assert int(f.attrs["bottle"]) == 0 and bool(f.attrs["sim"])
            assert math.isnan(f.attrs["setpoint"]) and f.attrs["p_init"] == f.attrs["p_rest"]
            t = f[TIME][...]
            p = f[PRESSURE][...]
            assert np.array_equal(t, f[BOTTLE_TIME][...]) and np.array_equal(p, f[BOTTLE_PRESSURE][...])
            assert t[0] >= 0.0 and t[-1] <= cfg.agents.manual.trial_s and t[-1] > cfg.agents.manual.trial_s - 0.1
            assert np.all(np.diff(t) > 0)
            rate = len(t) / cfg.agents.manual.trial_s
            assert rate == pytest.approx(cfg.sim.devices.pressure.rate_hz, rel=0.06)     # ~50 Hz
            assert np.median(np.diff(t)) == pytest.approx(0.02, rel=0.1)
            assert float(f.attrs["rate_hz"]) == pytest.approx(rate)
            assert p.max() - f.attrs["p_rest"] > 500.0                # the person squeezed
        s = score_trial(r.file)
        assert isinstance(s, TrialScore) and s.agent == "manual"
        assert s.sigma_pa == pytest.approx(r.sigma_pa)
        assert math.isnan(s.flow_g_s)                                  # no scale in a manual trial
    m = read_manifest(out)
    assert [t["person"] for t in m["trials"]] == [0] * len(outcome.status.results)
    assert m["runs"][0]["agent"] == "manual" and m["runs"][0]["people"] == 1


# ---------------------------------------------------------------------------
# The rig of just the pressure sensor
# ---------------------------------------------------------------------------


def test_build_rig_kinds() -> None:
    cfg = load_config(None)
    clock = VirtualClock()
    rig = build_rig(cfg, clock, kinds=("pressure",))
    assert list(rig.devices()) == ["pressure"]
    assert rig.gripper is None and rig.scale is None and rig.arm is None and rig.camera is None
    full = build_rig(cfg, VirtualClock())
    assert list(full.devices()) == ["pressure", "scale", "tactile", "camera", "gripper", "arm"]
    assert "trigger" in build_rig(cfg, VirtualClock(), trigger=True).devices()
    manual = build_rig(cfg, VirtualClock(), kinds=("pressure", "hand"))      # the manual trials' rig
    assert list(manual.devices()) == ["pressure", "hand"] and isinstance(manual.hand, SimHand) and manual.sim
    with pytest.raises(DeviceError, match="pressure sensor"):
        build_rig(cfg, VirtualClock(), kinds=("scale",))
    with pytest.raises(DeviceError, match="no device kind"):
        build_rig(cfg, VirtualClock(), kinds=("pressure", "laser"))
    with pytest.raises(DeviceError, match="needs a trigger, but rig.trigger.driver = 'none'"):
        build_rig(load_config(None, sets=["rig.trigger.driver=none"]), VirtualClock(), trigger=True)
    with pytest.raises(DeviceError, match="needs a camera"):
        build_rig(load_config(None, sets=["rig.camera.driver=none"]), VirtualClock(), kinds=("pressure", "camera"))


# ---------------------------------------------------------------------------
# The simulated people
# ---------------------------------------------------------------------------


def test_people_are_deterministic_and_differ(tmp_path: Path) -> None:
    cfg = _cfg(fill_g=140.0)
    a, _ = _run(cfg, tmp_path / "a", people=2)
    b, _ = _run(cfg, tmp_path / "b", people=2)
    sa = [r.sigma_pa for r in a.status.results]
    assert sa == [r.sigma_pa for r in b.status.results]
    assert {r.bottle for r in a.status.results} == {0, 1}          # each person had a bottle
    c, _ = _run(load_config(None, sets=["seed=5", "sim.bottle.fill_g=140.0", "sim.bottle.fill_jitter_g=0"]),
                tmp_path / "c", people=2)
    assert [r.sigma_pa for r in c.status.results] != sa


def test_person_skills_span_the_range() -> None:
    cfg = load_config(None).sim.hand
    hand = HandModel(cfg, world=None, rng=np.random.default_rng(3))
    people = [hand.new_person(i) for i in range(5)]
    skills = sorted(p.skill for p in people)
    assert skills[-1] - skills[0] > 0.6 and max(np.diff(skills)) < 0.4
    # The same person whatever came before: person 3 drawn alone is person 3.
    alone = HandModel(cfg, world=None, rng=np.random.default_rng(3)).new_person(3)
    assert alone == people[3]
    best = max(people, key=lambda p: p.skill)
    worst = min(people, key=lambda p: p.skill)
    assert best.tremor_ml < worst.tremor_ml and best.min_step_ml < worst.min_step_ml
    assert best.delay_s < worst.delay_s and best.weights[0] > worst.weights[0]


def test_cli_manual_options(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = str(tmp_path / "x")
    assert main(["collect", "--agent", "manual", "--bottles", "2", "--out", out]) == 2
    assert "--people" in capsys.readouterr().err
    assert main(["collect", "--agent", "pi", "--people", "2", "--out", out]) == 2
    assert "--people is for --agent manual" in capsys.readouterr().err
    assert main(["collect", "--agent", "manual", "--operator", "model", "--out", out]) == 2
    assert not (tmp_path / "x").exists()
    assert main(["collect", "--agent", "manual", "--people", "1", "--trials", "1", "-q", "--out", out]) == 0
    assert len(list((tmp_path / "x").glob("episode_*.hdf5"))) == 1
    assert "manual trials per person" in capsys.readouterr().out


def test_reproduce_asks_the_rigs_hand(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`reproduce`'s manual stage plugs nobody in: on a rig whose hand is a person, the person is prompted."""
    from rich.console import Console

    from squeezelab.reproduce import Study, StudyPlan

    asked: list[str] = []
    monkeypatch.setattr("builtins.input", lambda text="": asked.append(text) or "")
    cfg = _cfg(**{"rig.hand.driver": "person", "protocol.settle_s": 0.05, "protocol.equalise_s": 0.05,
                  "protocol.average_s": 0.05})
    study = Study(cfg, tmp_path, StudyPlan(manual_people=1), seed=0,
                  console=Console(file=open(tmp_path / "log.txt", "w")), quiet=True)
    summary = study.stage_manual(lambda _f: None)
    assert summary["trials"] == 0                        # nobody turned the simulated bottle: empty at once
    assert len(asked) == 4 and "Person 1 of 1" in asked[0]
