"""The ACT model: shapes, the CVAE, position embeddings, the masked loss, and that it learns."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from squeezelab.agents.act.model import (  # noqa: E402
    ACT, ModelSpec, act_loss, sine_embedding_2d, sine_table_1d,
)
from squeezelab.config import ACTConfig  # noqa: E402
from fakes.act import tiny  # noqa: E402


def spec(**kw) -> ModelSpec:
    base = dict(state_dim=13, action_dim=1, chunk_size=10, image_size=(24, 32), dim_model=32, n_heads=2,
                dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=4,
                dropout=0.0)
    base.update(kw)
    return ModelSpec(**base)


def inputs(b: int = 3, hw=(24, 32), chunk: int = 10):
    g = torch.Generator().manual_seed(1)
    images = torch.randint(0, 256, (b, *hw, 3), dtype=torch.uint8, generator=g)
    state = torch.randn(b, 13, generator=g)
    actions = torch.randn(b, chunk, 1, generator=g)
    is_pad = torch.zeros(b, chunk, dtype=torch.bool)
    is_pad[0, 6:] = True
    return images, state, actions, is_pad


def test_shapes_training_and_inference():
    m = ACT(spec())
    images, state, actions, is_pad = inputs()
    out = m(images, state, actions, is_pad)
    assert out.actions.shape == (3, 10, 1)
    assert out.mu.shape == (3, 4) and out.logvar.shape == (3, 4)
    m.eval()
    with torch.no_grad():
        inf = m(images, state)
        assert inf.actions.shape == (3, 10, 1) and inf.mu is None
        assert m.predict(images[:1], state[:1]).shape == (1, 10, 1)


def test_default_architecture_matches_the_paper_settings():
    c = ACTConfig()
    assert (c.chunk_size, c.dim_model, c.n_heads, c.dim_feedforward) == (10, 512, 8, 3200)
    assert (c.n_encoder_layers, c.n_decoder_layers, c.n_vae_encoder_layers, c.latent_dim) == (4, 1, 4, 32)
    assert (c.dropout, c.kl_weight, c.lr, c.lr_backbone, c.weight_decay) == (0.1, 10.0, 1e-5, 1e-5, 1e-4)
    m = ACT(ModelSpec.from_config(c, 13, 1, (72, 96)))
    assert len(m.encoder.layers) == 4 and len(m.decoder.layers) == 1 and len(m.vae_encoder.layers) == 4
    assert m.query_pos.weight.shape == (10, 512)
    assert m.input_proj.weight.shape == (512, 512, 1, 1)


def test_layer_counts_are_configurable():
    m = ACT(spec(n_decoder_layers=3, n_encoder_layers=2))
    assert len(m.decoder.layers) == 3 and len(m.encoder.layers) == 2
    images, state, actions, is_pad = inputs()
    assert m(images, state, actions, is_pad).actions.shape == (3, 10, 1)


def test_inference_ignores_the_action_input_and_uses_a_zero_latent():
    m = ACT(spec()).eval()
    images, state, actions, is_pad = inputs()
    with torch.no_grad():
        a = m(images, state).actions
        z = torch.zeros(3, 4)
        # the same as feeding the latent projection an explicit zero
        assert torch.allclose(m.latent_proj(z), m.latent_proj.bias.expand(3, -1))
        post = m(images, state, actions, is_pad, sample_latent=False).actions
    assert not torch.allclose(a, post)      # the CVAE latent does change the prediction


def test_padded_actions_do_not_reach_the_latent():
    m = ACT(spec()).eval()
    images, state, actions, is_pad = inputs()
    changed = actions.clone()
    changed[0, 6:] += 100.0                 # only padded steps of sample 0
    with torch.no_grad():
        mu1, _ = m.encode_latent(m.normalise_state(state), m.normalise_actions(actions), is_pad)
        mu2, _ = m.encode_latent(m.normalise_state(state), m.normalise_actions(changed), is_pad)
    torch.testing.assert_close(mu1, mu2)


def test_loss_counts_only_valid_steps():
    m = ACT(spec())
    images, state, actions, is_pad = inputs()
    out = m(images, state, actions, is_pad, sample_latent=False)
    target = m.normalise_actions(actions)
    l1 = act_loss(out, target, is_pad, kl_weight=0.0)["l1"]
    valid = ~is_pad
    manual = (out.actions - target).abs()[valid].mean()
    torch.testing.assert_close(l1, manual)
    moved = target.clone()
    moved[0, 6:] += 50.0
    torch.testing.assert_close(act_loss(out, moved, is_pad, 0.0)["l1"], l1)
    moved[0, 0] += 50.0
    assert act_loss(out, moved, is_pad, 0.0)["l1"] > l1 + 1.0


def test_kl_term():
    m = ACT(spec())
    images, state, actions, is_pad = inputs()
    out = m(images, state, actions, is_pad)
    target = m.normalise_actions(actions)
    out.mu = torch.zeros_like(out.mu)
    out.logvar = torch.zeros_like(out.logvar)
    assert float(act_loss(out, target, is_pad, 10.0)["kl"]) == 0.0
    out.mu = torch.ones_like(out.mu)          # KL = 0.5 * sum(mu^2) = 0.5 * 4 per sample
    parts = act_loss(out, target, is_pad, 10.0)
    assert math.isclose(float(parts["kl"]), 2.0, rel_tol=1e-6)
    assert math.isclose(float(parts["loss"].detach()), float(parts["l1"].detach()) + 20.0, rel_tol=1e-6)


def test_normalisation_buffers_round_trip():
    m = ACT(spec())
    stats = {"state_mean": [1.0] * 13, "state_std": [2.0] * 13, "action_mean": [0.5], "action_std": [0.25]}
    m.set_stats(stats)
    a = torch.tensor([[[1.5]]])
    torch.testing.assert_close(m.unnormalise_actions(m.normalise_actions(a)), a)
    assert m.stats()["action_std"] == [0.25]
    assert "state_mean" in m.state_dict()
    with pytest.raises(ValueError, match="state_mean"):
        m.set_stats({**stats, "state_mean": [0.0] * 12})


def test_images_are_imagenet_normalised_channels_last():
    m = ACT(spec())
    img = torch.full((1, 24, 32, 3), 255, dtype=torch.uint8)
    x = m.normalise_images(img)
    assert x.shape == (1, 3, 24, 32) and x.is_contiguous(memory_format=torch.channels_last)
    expected = (1.0 - torch.tensor([0.485, 0.456, 0.406])) / torch.tensor([0.229, 0.224, 0.225])
    torch.testing.assert_close(x[0, :, 0, 0], expected)
    with pytest.raises(ValueError, match="uint8"):
        m.normalise_images(img.float())


def test_position_embeddings():
    t = sine_table_1d(12, 8)
    assert t.shape == (12, 8)
    torch.testing.assert_close(t[0], torch.tensor([0.0, 1.0] * 4))
    assert math.isclose(float(t[3, 0]), math.sin(3.0), rel_tol=1e-6)
    p = sine_embedding_2d(3, 4, 16)
    assert p.shape == (12, 16)
    # rows of the grid share the first half (row code), columns the second half
    torch.testing.assert_close(p[0, :8], p[3, :8])
    torch.testing.assert_close(p[0, 8:], p[4, 8:])
    assert len({tuple(r) for r in p.numpy().round(5).tolist()}) == 12


@pytest.mark.slow
@pytest.mark.timeout(480)         # 157 s loaded
def test_loss_falls_on_a_tiny_dataset(act_data):
    """A few dozen steps on three trials: the executed prediction (zero latent) fits the training
    chunks much better than at the start."""
    from squeezelab.training.data import ChunkDataset, compute_stats, scan
    from squeezelab.training.act import make_optimizer

    torch.manual_seed(0)
    trials, _ = scan([act_data])
    cfg = tiny(lr=1e-3, lr_backbone=1e-3)
    ds = ChunkDataset(trials, cfg.chunk_size, trials[0].image_hw)
    m = ACT(ModelSpec.from_config(cfg, 13, 1, trials[0].image_hw))
    m.set_stats(compute_stats(trials, cfg.std_floor))
    m.calibrate_backbone(torch.from_numpy(ds.batch(np.arange(0, len(ds), max(1, len(ds) // 32)))["images"]))
    fixed = {k: torch.from_numpy(v) for k, v in ds.batch(np.arange(0, len(ds), max(1, len(ds) // 24))).items()}

    def executed_l1() -> float:
        m.eval()
        with torch.no_grad():
            out = m(fixed["images"], fixed["state"])
        m.train()
        return float(act_loss(out, m.normalise_actions(fixed["actions"]), fixed["is_pad"], 0.0)["l1"])

    opt = make_optimizer(m, cfg)
    rng = np.random.default_rng(0)
    before = executed_l1()
    losses = []
    for _ in range(60):
        b = {k: torch.from_numpy(v) for k, v in ds.batch(rng.integers(0, len(ds), 8)).items()}
        parts = act_loss(m(b["images"], b["state"], b["actions"], b["is_pad"]),
                         m.normalise_actions(b["actions"]), b["is_pad"], cfg.kl_weight)
        opt.zero_grad()
        parts["loss"].backward()
        opt.step()
        losses.append(float(parts["loss"].detach()))
    after = executed_l1()
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:5])
    assert after < 0.7 * before, (before, after)
