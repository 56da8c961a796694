"""`squeezelab tune`: the model and the rule on known data, the whole procedure on the simulated rig,
the refusals, and the config it writes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from squeezelab.cli import main
from squeezelab.config import load_config
from squeezelab.tune import (
    INTEGRATING_TAU_S,
    Model,
    TuneRefused,
    TuneSettings,
    Validation,
    fit_fopdt,
    refine_offset,
    relay_ipdt,
    simc,
    tune,
)

TS = 1.0 / 15.0


def _simulate_fopdt(v: np.ndarray, gain: float, tau: float, delay: int, noise: float, seed: int = 0) -> np.ndarray:
    """x[k+1] = a x[k] + (1 - a) K v[k - delay], plus white measurement noise."""
    a = math.exp(-TS / tau)
    x = np.zeros(len(v))
    for k in range(len(v) - 1):
        u = v[k - delay] if k >= delay else v[0]
        x[k + 1] = a * x[k] + (1 - a) * gain * u
    return x + np.random.default_rng(seed).normal(0, noise, len(v))


def test_fit_recovers_a_known_first_order_plus_dead_time():
    rng = np.random.default_rng(1)
    v = np.repeat(rng.choice([-1.0, 1.0], 60), 5)          # a random binary sequence, 5 steps a level
    p = _simulate_fopdt(v, gain=800.0, tau=1.5, delay=2, noise=5.0)
    m = fit_fopdt(v, p, TS)
    assert m.delay_steps == 2
    assert m.tau_s == pytest.approx(1.5, rel=0.2)
    assert m.gain_pa_per_mm_s == pytest.approx(800.0, rel=0.2)
    assert m.r2 > 0.9


def test_fit_refuses_a_constant_input():
    with pytest.raises(TuneRefused, match="no excitation"):
        fit_fopdt(np.ones(100), np.random.default_rng(0).normal(0, 1, 100), TS)


def test_relay_formulas_on_an_ideal_integrating_plant():
    # k' = 500 Pa/s per mm/s, h = 1 mm/s, bias exact, band 20 Pa, dead time 0.1 s:
    # the swing overshoots the band by k' h theta = 50 Pa, each half period is 2a / (k' h).
    k, h, band, theta = 500.0, 1.0, 20.0, 0.1
    a = band + k * h * theta
    half = 2 * a / (k * h)
    periods = [{"amp": a, "h": h, "t_close": half, "t_open": half, "band": band}] * 4
    slope, th = relay_ipdt(periods)
    assert slope == pytest.approx(k)
    assert th == pytest.approx(theta)
    # A bias error makes the halves unequal but leaves k' as it is.
    skew = [{"amp": a, "h": h, "t_close": 2 * a / (k * 0.6), "t_open": 2 * a / (k * 1.4), "band": band}]
    assert relay_ipdt(skew)[0] == pytest.approx(k)


def test_simc_rule_in_the_papers_discrete_law():
    m = Model(gain_pa_per_mm_s=1000.0, tau_s=2.0, theta_s=0.05, slope_pa_s_per_mm_s=500.0, r2=1, residual_pa=0,
              delay_steps=0)
    g = simc(m, TS)
    kc = 2.0 / (1000.0 * (0.05 + 0.05))                  # tau / (K (tau_c + theta)), tau_c = theta
    ti = min(2.0, 4 * (0.05 + 0.05))
    assert g["kc_mm_s_pa"] == pytest.approx(kc)
    assert g["ti_s"] == pytest.approx(ti)
    assert g["kp"] == pytest.approx(kc * TS)
    assert g["ki"] == pytest.approx(kc * TS / ti)
    assert g["alpha"] == pytest.approx(math.exp(-TS / (10 * ti)))
    # A short time constant sets the integral time.
    fast = Model(gain_pa_per_mm_s=100.0, tau_s=0.2, theta_s=0.05, slope_pa_s_per_mm_s=500.0, r2=1, residual_pa=0,
                 delay_steps=0)
    assert simc(fast, TS)["ti_s"] == pytest.approx(0.2)
    with pytest.raises(TuneRefused, match="wrong-signed"):
        simc(Model(-1.0, 1.0, 0.05, -1.0, 1, 0, 0), TS)


def test_refine_offset_hits_the_median_on_a_known_law():
    # Flows that follow Q = c (head + offset)^2 exactly: the refined offset puts the median on the target.
    heads = [600.0, 500.0, 400.0, 300.0, 200.0]
    c = 1.2 / (400.0 + 900.0) ** 2
    v = Validation("x", [30.0] * 5, [c * (h + 1200.0) ** 2 for h in heads], ["scale"] * 5, [True] * 5, 1, 0.0,
                   heads=heads, offsets=[1200.0] * 5)
    off = refine_offset(v, 2.0, 1.2)
    assert off == pytest.approx(900.0, rel=1e-3)
    assert math.isnan(refine_offset(Validation("x", [], [], [], [], 0, 0.0), 2.0, 1.2))


@pytest.fixture(scope="module")
def default_tuned(tmp_path_factory):
    cfg = load_config(None, overrides={"rig.camera": {"driver": "none"}})
    return tune(cfg, compare=True, workdir=tmp_path_factory.mktemp("tune"))


def test_tune_on_the_default_bottle_meets_the_targets(default_tuned):
    r = default_tuned
    i = r.ident
    assert i.rig_seconds <= 60.0 and i.probe_s <= 16.0
    assert i.settle is not None and r.tuned.protocol.settle_s == pytest.approx(i.settle.settle_s)
    assert 0 < r.tuned.agents.pi.kp_mm_pa < 0.01 and 0 < r.tuned.agents.pi.ki_mm_pa_s < 0.05
    assert 0.9 < r.tuned.agents.pi.alpha <= 1.0
    # The paper's 1.2 kPa is the working point of this bottle: the offset found is near it.
    assert r.tuned.agents.pi.setpoint_offset_pa == pytest.approx(1200.0, rel=0.15)
    assert r.tuned.protocol.grasp_width_mm == pytest.approx(r.current.grasp_width_mm)
    v, b = r.validation.summary(), r.baseline.summary()
    assert v["sigma_mean"] <= 1.15 * b["sigma_mean"]
    assert v["sigma_mean"] <= 35.0
    assert abs(v["flow_median"] - 1.2) <= 0.25 * 1.2
    assert v["on_scale"] == v["trials"] > 0
    assert v["bottles_empty"] == 1
    assert all(r.checks(1.2).values())


def test_the_identification_goes_through_the_protocol_only(default_tuned, tmp_path):
    # One trial file of the ordinary protocol, agent "tune", regulation time within the limit.
    from squeezelab.episodes import list_episodes, read_episode

    cfg = load_config(None, overrides={"rig.camera": {"driver": "none"}})
    tune(cfg, trials=0, workdir=tmp_path)
    files = list_episodes(tmp_path / "identify")
    assert len(files) == 1
    ep = read_episode(files[0])
    assert ep.agent == "tune" and ep.attrs["tune"] == "identification"
    assert ep.time[-1] <= 60.0
    assert np.nanmin(ep.qpos[:, 0]) > cfg.safety.w_min_mm


def test_cli_writes_a_config_that_loads_and_collects(tmp_path, capsys):
    out = tmp_path / "tuned.toml"
    assert main(["tune", "--trials", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "current" in text and "tuned" in text and "SIMC" in text
    cfg = load_config(out)
    assert cfg.agents.pi.kp_mm_pa != 4e-4
    assert cfg.protocol.grasp_width_mm == pytest.approx(64.5)
    # The settle time measured after inverting is written beside the gains (never below the paper's 3 s).
    assert "settle after inverting" in text and "settle" in out.read_text().splitlines()[1]
    assert 3.0 <= cfg.protocol.settle_s <= 15.0
    assert main(["collect", "--config", str(out), "--trials", "1", "--out", str(tmp_path / "run"), "-q",
                 "--set", "rig.camera.driver=none"]) == 0


@pytest.mark.parametrize("sets, why", [
    (["sim.devices.pressure.noise_pa=400"], "too noisy"),
    (["safety.w_min_mm=58"], "saturation"),
    (["sim.bottle.orifice.diameter_mm=9"], "no response"),
])
def test_refuses_in_one_line_with_exit_2(sets, why, capsys):
    argv = ["tune", "--trials", "0"]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert why in err
    assert len(err.splitlines()) == 1


def test_a_preset_tunes_and_meets_the_targets(tmp_path):
    # A Newtonian liquid: barely flows at +1.2 kPa, the tune raises the offset.
    cfg = load_config(None, sets=["sim.bottle.preset=honey-bear", "rig.camera.driver=none"])
    r = tune(cfg, workdir=tmp_path)
    assert r.tuned.agents.pi.setpoint_offset_pa > 1500.0
    v = r.validation.summary()
    assert v["sigma_mean"] <= 35.0 and abs(v["flow_median"] - 1.2) <= 0.3
    assert v["on_scale"] == v["trials"] and v["bottles_empty"] == 1
    assert r.ident.model.tau_s < INTEGRATING_TAU_S


def test_settings_default_is_documented():
    s = TuneSettings()
    assert s.duration_s <= 60.0 and s.target_flow_g_s == pytest.approx(1.2)
    assert Path(__file__).parents[1].joinpath("docs", "tuning.md").is_file()


def test_generalise_tables_pi_and_a_policy_per_preset(act_ckpt, tmp_path, capsys):
    # Tiny camera and short trials, as the tiny checkpoint was trained with (tests/fakes/act.py).
    sets = ["rig.camera.height=24", "rig.camera.width=32", "protocol.max_duration_s=20"]
    argv = ["generalise", "--presets", "condiment-xanthan,hot-sauce-150", "--checkpoint", f"pi={act_ckpt}",
            "--as-configured", "--trials", "1", "--out", str(tmp_path)]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "σ per bottle preset (seed 0)" in out
    for name in ("condiment", "hot-sauc"):
        assert name in out
    assert out.count("Π pi") == 2 and out.count(" PI ") >= 2
    assert len(list((tmp_path / "hot-sauce-150" / "act-pi").glob("episode_*.hdf5"))) == 1


# ---------------------------------------------------------------------------
# Input ablation (agents.act.drop_inputs): the policy never sees what is left out
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("drop, varied", [(("image",), "image"), (("tactile",), "tactile"),
                                          (("opening",), "opening")])
def test_an_input_left_out_does_not_change_the_policy(drop, varied):
    torch = pytest.importorskip("torch")
    from squeezelab.agents.act.model import ACT, ModelSpec
    from squeezelab.config import ACTConfig

    cfg = ACTConfig.tiny(drop_inputs=list(drop))
    spec = ModelSpec.from_config(cfg, state_dim=13, action_dim=1, image_size=(24, 32))
    assert ModelSpec.from_dict(spec.to_dict()) == spec
    torch.manual_seed(0)
    model = ACT(spec).eval()
    g = torch.Generator().manual_seed(1)
    img = torch.randint(0, 256, (2, 24, 32, 3), dtype=torch.uint8, generator=g)
    state = torch.randn(2, 13, generator=g)
    img2, state2 = img.clone(), state.clone()
    if varied == "image":
        img2 = torch.randint(0, 256, (2, 24, 32, 3), dtype=torch.uint8, generator=g)
    elif varied == "tactile":
        state2[:, 1:] = torch.randn(2, 12, generator=g)
    else:
        state2[:, 0] = torch.randn(2, generator=g)
    with torch.no_grad():
        a, b = model.predict(img, state), model.predict(img2, state2)
        assert torch.allclose(a, b)
        # ... while the inputs kept still matter.
        other = state.clone()
        other[:, 0 if varied != "opening" else 1] += 3.0
        assert not torch.allclose(a, model.predict(img, other))


def test_drop_inputs_is_a_config_option():
    cfg = load_config(None, sets=['agents.act.drop_inputs=["image", "tactile"]'])
    assert cfg.agents.act.drop_inputs == ("image", "tactile")
    with pytest.raises(Exception):
        load_config(None, sets=['agents.act.drop_inputs=["pressure"]'])
