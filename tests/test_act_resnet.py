"""The project's ResNet18: torchvision's names and shapes, frozen batch norm, calibration, folding."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from squeezelab.agents.act.resnet import (  # noqa: E402
    FrozenBatchNorm2d, ResNet18, calibrate_frozen_bn, load_pretrained_file, load_torchvision_state_dict,
)


def torchvision_resnet18_state_dict() -> dict[str, torch.Tensor]:
    """What ``torchvision.models.resnet18().state_dict()`` holds, written out from torchvision's naming
    scheme (no torchvision, no download): random tensors of the right shapes."""
    g = torch.Generator().manual_seed(0)
    sd: dict[str, torch.Tensor] = {}

    def bn(prefix: str, c: int) -> None:
        sd[f"{prefix}.weight"] = torch.rand(c, generator=g) + 0.5
        sd[f"{prefix}.bias"] = torch.randn(c, generator=g)
        sd[f"{prefix}.running_mean"] = torch.randn(c, generator=g)
        sd[f"{prefix}.running_var"] = torch.rand(c, generator=g) + 0.5
        sd[f"{prefix}.num_batches_tracked"] = torch.tensor(12345)

    sd["conv1.weight"] = torch.randn(64, 3, 7, 7, generator=g) * 0.05
    bn("bn1", 64)
    cin = 64
    for layer, cout in ((1, 64), (2, 128), (3, 256), (4, 512)):
        for block in (0, 1):
            p = f"layer{layer}.{block}"
            first_in = cin if block == 0 else cout
            sd[f"{p}.conv1.weight"] = torch.randn(cout, first_in, 3, 3, generator=g) * 0.05
            bn(f"{p}.bn1", cout)
            sd[f"{p}.conv2.weight"] = torch.randn(cout, cout, 3, 3, generator=g) * 0.05
            bn(f"{p}.bn2", cout)
            if block == 0 and layer > 1:
                sd[f"{p}.downsample.0.weight"] = torch.randn(cout, cin, 1, 1, generator=g) * 0.05
                bn(f"{p}.downsample.1", cout)
        cin = cout
    sd["fc.weight"] = torch.randn(1000, 512, generator=g) * 0.01
    sd["fc.bias"] = torch.randn(1000, generator=g)
    return sd


def test_key_scheme_is_torchvisions():
    sd = torchvision_resnet18_state_dict()
    # 20 convolutions, 20 batch norms x 5 entries, fc weight and bias: torchvision's 122 entries
    assert len(sd) == 20 + 20 * 5 + 2
    ours = ResNet18().state_dict()
    expected = {k for k in sd if not k.endswith("num_batches_tracked")}
    assert set(ours) == expected
    for k in expected:
        assert ours[k].shape == sd[k].shape, k


def test_torchvision_state_dict_loads_strictly():
    sd = torchvision_resnet18_state_dict()
    m = ResNet18()
    m.load_state_dict(dict(sd), strict=True)          # num_batches_tracked dropped by the frozen BN
    assert torch.equal(m.conv1.weight, sd["conv1.weight"])
    assert torch.equal(m.layer4[1].bn2.running_var, sd["layer4.1.bn2.running_var"])
    assert torch.equal(m.layer3[0].downsample[1].bias, sd["layer3.0.downsample.1.bias"])
    assert torch.equal(m.fc.weight, sd["fc.weight"])


def test_load_into_backbone_without_classifier(tmp_path):
    sd = torchvision_resnet18_state_dict()
    path = tmp_path / "resnet18.pth"
    torch.save(sd, path)
    m = ResNet18(include_fc=False)
    load_pretrained_file(m, path)                      # torch.load(weights_only=True), fc.* skipped
    assert not hasattr(m, "fc")
    assert torch.equal(m.layer2[0].conv1.weight, sd["layer2.0.conv1.weight"])


def test_wrong_shape_or_key_is_one_line():
    sd = torchvision_resnet18_state_dict()
    bad = dict(sd)
    bad["layer1.0.conv1.weight"] = torch.zeros(64, 64, 1, 1)
    with pytest.raises(ValueError, match="layer1.0.conv1.weight has shape") as e:
        load_torchvision_state_dict(ResNet18(), bad)
    assert "\n" not in str(e.value)
    missing = {k: v for k, v in sd.items() if k != "layer3.1.bn1.weight"}
    with pytest.raises(ValueError, match="missing 'layer3.1.bn1.weight'"):
        load_torchvision_state_dict(ResNet18(), missing)


def test_not_a_weights_file(tmp_path):
    p = tmp_path / "junk.pth"
    p.write_bytes(b"not a torch file at all")
    with pytest.raises(ValueError, match="not a readable torch weights file"):
        load_pretrained_file(ResNet18(include_fc=False), p)


def test_feature_map_shape():
    m = ResNet18(include_fc=False).eval()
    with torch.no_grad():
        f = m.features(torch.randn(2, 3, 72, 96))
        assert f.shape == (2, 512, 3, 3)
        assert m.features(torch.randn(1, 3, 40, 50)).shape == (1, 512, 2, 2)


def test_frozen_bn_is_buffers_and_affine():
    bn = FrozenBatchNorm2d(4)
    assert list(bn.parameters()) == []
    assert set(dict(bn.named_buffers())) == {"weight", "bias", "running_mean", "running_var"}
    bn.weight.copy_(torch.tensor([1.0, 2.0, 0.5, 1.0]))
    bn.bias.copy_(torch.tensor([0.0, 1.0, -1.0, 0.0]))
    bn.running_mean.copy_(torch.tensor([0.5, 0.0, 1.0, -2.0]))
    bn.running_var.copy_(torch.tensor([4.0, 1.0, 0.25, 1.0]))
    x = torch.randn(3, 4, 5, 5)
    ref = torch.nn.functional.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias,
                                         training=False, eps=bn.eps)
    torch.testing.assert_close(bn(x), ref)


def test_calibration_normalises_the_activations():
    torch.manual_seed(0)
    m = ResNet18(include_fc=False).eval()
    x = torch.randn(16, 3, 64, 64) * 3 + 1
    seen = {}
    h = m.layer4[1].bn2.register_forward_hook(lambda mod, i, o: seen.update(out=o))
    with torch.no_grad():
        m.features(x)
        before = seen["out"].std().item()
        calibrate_frozen_bn(m, x)
        m.features(x)
        after = seen["out"]
    h.remove()
    # Uncalibrated (identity) batch norms let the activations drift far from unit scale
    assert abs(before - 1.0) > 0.5
    assert after.mean(dim=(0, 2, 3)).abs().max() < 1e-3
    assert (after.var(dim=(0, 2, 3), unbiased=False) - 1).abs().max() < 1e-2


def test_folding_batch_norms_keeps_the_output():
    from squeezelab.agents.act.policy import fold_batch_norms

    sd = torchvision_resnet18_state_dict()
    m = ResNet18(include_fc=False).eval()
    load_torchvision_state_dict(m, sd)
    x = torch.randn(2, 3, 48, 64)
    with torch.no_grad():
        ref = m.features(x)
        fold_batch_norms(m)
        assert not any(isinstance(mod, FrozenBatchNorm2d) for mod in m.modules())
        got = m.features(x)
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-4 * ref.abs().max().item())
