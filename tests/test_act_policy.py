"""The ACT agent: checkpoint round trip, the observation spec check, temporal ensembling."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from squeezelab.agents.act.checkpoint import (  # noqa: E402
    CheckpointError, load_checkpoint, save_checkpoint, weights_id,
)
from squeezelab.agents.act.policy import ACTAgent, SpecMismatch, TemporalEnsembler  # noqa: E402
from squeezelab.agents.base import Observation, TrialContext  # noqa: E402
from squeezelab.agents.registry import AGENTS, make_agent  # noqa: E402
from squeezelab.config import ConfigError  # noqa: E402
from squeezelab.episodes import QPOS_NAMES  # noqa: E402
from fakes.act import CAMERA, rig_config  # noqa: E402


def obs(seed: int = 0, hw=CAMERA) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(t=0.5, width=55.0 + seed, tactile=rng.normal(0, 0.3, (4, 3)).astype(np.float32),
                       pressure=float("nan"), image=rng.integers(0, 256, (*hw, 3), dtype=np.uint8))


CTX = TrialContext(trial=0, bottle=0, p_rest=101325.0, p_init=101325.0, control_period=1 / 15, w_min=20.0,
                   w_grasp=66.0)


# -- checkpoints ---------------------------------------------------------------------


def test_checkpoint_holds_what_eval_and_scoring_need(act_ckpt, act_data):
    from squeezelab.episodes import dataset_id

    for name in ("best.pt", "last.pt"):
        # plain tensors and JSON only: loads with weights_only=True, no class is unpickled
        raw = torch.load(act_ckpt / name, weights_only=True)
        assert isinstance(raw["meta"], str) and json.loads(raw["meta"])
        assert all(isinstance(v, torch.Tensor) for v in raw["weights"].values())
    ck = load_checkpoint(act_ckpt)                       # a folder means best.pt
    assert ck.path.name == "best.pt"
    m = ck.meta
    assert m["trained_on"] == "pi"
    assert m["dataset_ids"] == [dataset_id(act_data)]
    assert m["observation"]["image_height"] == CAMERA[0] and m["observation"]["image_width"] == CAMERA[1]
    assert m["observation"]["state_names"] == list(QPOS_NAMES)
    assert m["software_version"] and m["config"]["chunk_size"] == 10
    assert len(m["stats"]["state_mean"]) == 13 and len(m["stats"]["action_std"]) == 1
    assert m["checkpoint_id"] == weights_id(ck.weights)
    last = load_checkpoint(act_ckpt / "last.pt")
    assert last.optimizer is not None and isinstance(last.rng["torch"], torch.Tensor)
    assert last.meta["step"] == 4
    assert not list(act_ckpt.glob(".*tmp"))             # atomic writes leave no temporary files


def test_round_trip_gives_the_same_actions(act_ckpt, tmp_path):
    # fp32 on every machine: with native bf16, precision "auto" would round both to bf16 differently
    a1 = ACTAgent.from_checkpoint(act_ckpt, fold_bn=False, precision="fp32")
    # save the loaded weights again, load them in a new agent (batch norms folded this time)
    ck = load_checkpoint(act_ckpt)
    path = tmp_path / "copy.pt"
    cid = save_checkpoint(path, ck.weights, ck.meta)
    assert cid == ck.checkpoint_id
    a2 = ACTAgent.from_checkpoint(path, precision="fp32")
    for seed in range(3):
        o = obs(seed)
        c1, c2 = a1.predict_chunk(o.image, o.state), a2.predict_chunk(o.image, o.state)
        assert c1.shape == (10, 1)
        np.testing.assert_allclose(c1, c2, rtol=1e-4, atol=1e-5)
    # and the same as the raw model in the checkpoint
    from squeezelab.agents.act.policy import model_from_checkpoint

    model = model_from_checkpoint(ck).eval()
    o = obs(7)
    ref = model.predict(torch.from_numpy(o.image)[None], torch.from_numpy(o.state)[None])[0].numpy()
    np.testing.assert_allclose(a2.predict_chunk(o.image, o.state), ref, rtol=1e-4, atol=1e-5)


def test_agent_executes_the_first_action(act_ckpt):
    agent = ACTAgent.from_checkpoint(act_ckpt)
    assert agent.name == "act" and agent.privileged is False
    agent.reset(CTX)
    o = obs(3)
    u = agent.act(o)
    assert isinstance(u, float) and math.isfinite(u)
    assert u == pytest.approx(float(agent.last_chunk[0, 0]))
    assert agent.act(o) == pytest.approx(u, abs=1e-6)       # pure: the same observation, the same move
    with pytest.raises(ValueError, match="24x32"):
        agent.act(obs(0, hw=(48, 64)))
    assert agent.latency_summary()["n"] == 2


def test_bf16_actions_close_to_fp32(act_ckpt):
    fp32 = ACTAgent.from_checkpoint(act_ckpt, precision="fp32")
    bf16 = ACTAgent.from_checkpoint(act_ckpt, precision="bf16")
    assert bf16.precision == "bf16"
    o = obs(1)
    a, b = fp32.predict_chunk(o.image, o.state), bf16.predict_chunk(o.image, o.state)
    scale = float(np.abs(np.asarray(fp32.model.action_std)).max())
    assert np.abs(a - b).max() < 0.1 * scale + 1e-3


def test_bad_checkpoints_are_one_line_errors(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="not a squeezelab ACT checkpoint .not a PyTorch file") as e:
        load_checkpoint(junk)
    assert "\n" not in str(e.value)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, other)
    with pytest.raises(CheckpointError, match="not a squeezelab ACT checkpoint"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="no best.pt"):
        load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_mismatched_rig_is_refused(act_ckpt):
    agent = ACTAgent.from_checkpoint(act_ckpt)
    agent.check_rig(rig_config(CAMERA))                    # the rig it was trained for
    with pytest.raises(SpecMismatch, match="trained on 24x32 images; this rig's camera gives 48x64"):
        agent.check_rig(rig_config((48, 64)))
    from squeezelab.config import load_config

    no_cam = load_config(None, overrides={"rig.camera": {"driver": "none"}})
    with pytest.raises(SpecMismatch, match="no camera"):
        agent.check_rig(no_cam)
    faster = load_config(None, overrides={"rig.camera.height": CAMERA[0], "rig.camera.width": CAMERA[1],
                                          "protocol.rate_hz": 30.0})
    with pytest.raises(SpecMismatch, match="15 Hz"):
        agent.check_rig(faster)
    agent.meta["observation"]["state_names"] = ["width_mm"]
    with pytest.raises(SpecMismatch, match="state"):
        agent.check_rig(rig_config(CAMERA))


def test_registry_entry_needs_a_checkpoint(act_ckpt):
    cfg = rig_config()
    assert "act" in AGENTS
    with pytest.raises(ConfigError, match="needs a trained checkpoint"):
        make_agent("act", cfg)
    a = make_agent("act", cfg, checkpoint=act_ckpt, temporal_ensemble=0.01)
    assert a.name == "act" and a.temporal_ensemble_coeff == 0.01


# -- temporal ensembling -----------------------------------------------------------------


def brute_force(chunks: list[np.ndarray], coeff: float) -> list[np.ndarray]:
    """For each step t: every chunk k <= t that covers t, oldest weighted exp(0), next exp(-coeff), ..."""
    out = []
    for t in range(len(chunks)):
        preds = [chunks[k][t - k] for k in range(len(chunks)) if k <= t < k + len(chunks[k])]
        w = np.exp(-coeff * np.arange(len(preds)))
        out.append(sum(wi * p for wi, p in zip(w, preds)) / w.sum())
    return out


@pytest.mark.parametrize("coeff", [0.0, 0.01, 0.5, -0.1])
def test_ensembler_matches_the_definition(coeff):
    rng = np.random.default_rng(4)
    chunks = [rng.normal(size=(5, 2)) for _ in range(12)]
    chunks[3][:] = 0.0                                       # exact zeros are predictions too
    ens = TemporalEnsembler(coeff, 5)
    got = [ens.update(c) for c in chunks]
    for g, e in zip(got, brute_force(chunks, coeff)):
        np.testing.assert_allclose(g, e, rtol=1e-12, atol=1e-12)


def test_ensembler_counts_zero_actions():
    ens = TemporalEnsembler(0.0, 3)
    assert ens.update(np.ones((3, 1)))[0] == 1.0
    # a chunk of zeros is averaged in (the original's `!= 0` test would have skipped it)
    assert ens.update(np.zeros((3, 1)))[0] == pytest.approx(0.5)
    ens.reset()
    assert ens.update(np.full((3, 1), 4.0))[0] == 4.0


def test_agent_with_ensembling(act_ckpt):
    plain = ACTAgent.from_checkpoint(act_ckpt)
    ens = ACTAgent.from_checkpoint(act_ckpt, temporal_ensemble_coeff=0.01)
    plain.reset(CTX)
    ens.reset(CTX)
    chunks = []
    got = []
    for k in range(4):
        o = obs(k)
        chunks.append(plain.predict_chunk(o.image, o.state))
        got.append(ens.act(o))
    expected = brute_force(chunks, 0.01)
    np.testing.assert_allclose(got, [e[0] for e in expected], rtol=1e-5, atol=1e-6)
    ens.reset(CTX)
    assert ens.act(obs(0)) == pytest.approx(float(chunks[0][0, 0]), abs=1e-5)
