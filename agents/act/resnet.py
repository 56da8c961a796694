"""ResNet18 with frozen batch norm, written here with torchvision's parameter names.

The module tree -- ``conv1``, ``bn1``, ``layer1.0.conv1`` ... ``layer4.1.bn2``,
``layerN.0.downsample.{0,1}``, ``fc`` -- and every shape match
``torchvision.models.resnet18``, so an ImageNet state dict saved from
torchvision (``torch.save(resnet18(weights=...).state_dict(), FILE)``) loads
as is with :func:`load_torchvision_state_dict`.  Nothing is ever downloaded:
the weights file is given by the operator (``--pretrained-backbone FILE``)
and read with ``torch.load(weights_only=True)``.

Batch norm is *frozen* (:class:`FrozenBatchNorm2d`): an affine map from
buffers ``weight``, ``bias``, ``running_mean``, ``running_var`` -- as in DETR
and ACT, because the batches are small (8) and batch statistics would be
noise.  Without ImageNet weights those buffers start as the identity, which
lets the activations grow block after block; :func:`calibrate_frozen_bn`
then sets them once from a batch of training images (each layer's input
mean and variance), so a backbone trained from scratch starts normalised.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from squeezelab.agents.act._torch import F, nn, torch

#: Stages of ResNet18: (name, output channels, stride of the first block).
STAGES: tuple[tuple[str, int, int], ...] = (("layer1", 64, 1), ("layer2", 128, 2), ("layer3", 256, 2),
                                            ("layer4", 512, 2))
BLOCKS_PER_STAGE = 2
FEATURE_CHANNELS = 512      # channels of layer4's output
FEATURE_STRIDE = 32         # layer4's output stride


class FrozenBatchNorm2d(nn.Module):
    """Batch norm with fixed statistics and affine parameters (buffers, not parameters).

    ``y = (x - running_mean) / sqrt(running_var + eps) * weight + bias``.  A
    torchvision ``BatchNorm2d`` state dict loads into it: its
    ``num_batches_tracked`` entry is dropped on load.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):  # type: ignore[override]
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)

    def scale_shift(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The per-channel affine map this layer applies: ``y = x * scale + shift``."""
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        return scale, self.bias - self.running_mean * scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale, shift = self.scale_shift()
        return x * scale.view(1, -1, 1, 1).to(x.dtype) + shift.view(1, -1, 1, 1).to(x.dtype)

    def extra_repr(self) -> str:
        return f"{self.weight.shape[0]}, eps={self.eps}"


def conv_bn(conv: nn.Conv2d, bn: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``bn(conv(x))``; with a frozen batch norm, as one convolution with scaled weights.

    A frozen batch norm is a fixed per-channel affine map, so
    ``bn(conv(x, W)) == conv(x, W * scale) + shift`` exactly (up to rounding);
    the gradient reaching ``W`` is the same.  Computing it that way saves a
    full pass over the activation in the forward and in the backward pass --
    about a fifth of the backbone's training step at 340x480.  A layer with a
    forward hook or pre-hook (:func:`calibrate_frozen_bn` watches its input)
    runs unfused, and so does anything that is not a frozen batch norm (``Identity``
    after :func:`~squeezelab.agents.act.policy.fold_batch_norms`).
    """
    if not isinstance(bn, FrozenBatchNorm2d) or bn._forward_pre_hooks or bn._forward_hooks:
        return bn(conv(x))
    scale, shift = bn.scale_shift()
    w = conv.weight * scale.view(-1, 1, 1, 1).to(conv.weight.dtype)
    b = shift if conv.bias is None else conv.bias * scale + shift
    return F.conv2d(x, w, b.to(w.dtype), conv.stride, conv.padding, conv.dilation, conv.groups)


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a shortcut (torchvision's ``BasicBlock``, same names)."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = _conv3x3(cin, cout, stride)
        self.bn1 = FrozenBatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(cout, cout)
        self.bn2 = FrozenBatchNorm2d(cout)
        self.downsample: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False),
                                            FrozenBatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ds = self.downsample
        if ds is None:
            identity = x
        elif len(ds) == 2:
            identity = conv_bn(ds[0], ds[1], x)
        else:
            identity = ds(x)
        out = self.relu(conv_bn(self.conv1, self.bn1, x))
        out = conv_bn(self.conv2, self.bn2, out)
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet18 whose :meth:`features` returns layer4's map (B, 512, ceil(H/32), ceil(W/32)).

    ``include_fc`` keeps torchvision's 1000-way classifier (``avgpool`` +
    ``fc``) so the module's state dict is exactly torchvision's; the ACT
    backbone leaves it out (it only needs the feature map) and
    :func:`load_torchvision_state_dict` skips the ``fc.*`` entries for it.
    """

    def __init__(self, include_fc: bool = True, num_classes: int = 1000) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = FrozenBatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = 64
        for name, cout, stride in STAGES:
            blocks = [BasicBlock(cin, cout, stride)] + [BasicBlock(cout, cout, 1)
                                                         for _ in range(BLOCKS_PER_STAGE - 1)]
            self.add_module(name, nn.Sequential(*blocks))
            cin = cout
        self.include_fc = include_fc
        if include_fc:
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(FEATURE_CHANNELS, num_classes)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                # torchvision's initialisation of the convolutions
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def features(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(conv_bn(self.conv1, self.bn1, x)))
        x = self.layer1(x)
        x = self.layer2(x)
        x = self.layer3(x)
        return self.layer4(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.features(x)
        if not self.include_fc:
            return f
        return self.fc(torch.flatten(self.avgpool(f), 1))


def torchvision_resnet18_keys() -> list[str]:
    """The state-dict keys of ``torchvision.models.resnet18()``, in order (used in messages)."""
    return list(ResNet18(include_fc=True).state_dict().keys())


def load_torchvision_state_dict(model: ResNet18, state: dict[str, torch.Tensor], source: str = "state dict") -> None:
    """Load a torchvision ResNet18 state dict strictly (every key and shape must match).

    ``num_batches_tracked`` entries are dropped; ``fc.*`` entries are dropped
    when ``model`` has no classifier.  Raises ``ValueError`` with a one-line
    message naming the first missing, unexpected or mis-shaped key.
    """
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{source}: not a state dict of tensors")
    state = {k.removeprefix("module."): v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    if not model.include_fc:
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        what = f"missing {missing[0]!r}" if missing else f"unexpected {unexpected[0]!r}"
        more = len(missing) + len(unexpected) - 1
        raise ValueError(f"{source}: not a torchvision ResNet18 state dict ({what}"
                         + (f" and {more} more" if more else "") + ")")
    for k, v in expected.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise ValueError(f"{source}: {k} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}")
    model.load_state_dict(state, strict=True)


def load_pretrained_file(model: ResNet18, path: str | Path) -> None:
    """Read a torchvision ResNet18 weights file (``torch.load(weights_only=True)``) into ``model``."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such backbone weights file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is one message
        raise ValueError(f"{path}: not a readable torch weights file ({type(e).__name__})") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    load_torchvision_state_dict(model, state, source=str(path))


def frozen_bn_layers(model: nn.Module) -> Iterable[FrozenBatchNorm2d]:
    return (m for m in model.modules() if isinstance(m, FrozenBatchNorm2d))


@torch.no_grad()
def calibrate_frozen_bn(model: ResNet18, images: torch.Tensor) -> None:
    """Set every frozen batch norm's statistics from ``images`` (normalised, NCHW).

    Runs one forward pass; just before each batch-norm layer runs, a hook
    stores the mean and variance of its input per channel, so that layer's
    output is normalised given the (already calibrated) layers before it.
    The affine ``weight``/``bias`` stay 1/0.  Meant for a backbone trained
    from scratch; a pretrained backbone keeps its ImageNet statistics.
    """
    handles = []

    def hook(mod: FrozenBatchNorm2d, inputs: tuple[torch.Tensor, ...]) -> None:
        x = inputs[0].float()
        mod.running_mean.copy_(x.mean(dim=(0, 2, 3)))
        mod.running_var.copy_(x.var(dim=(0, 2, 3), unbiased=False))

    for m in frozen_bn_layers(model):
        handles.append(m.register_forward_pre_hook(hook))
    try:
        model.features(images.float())
    finally:
        for h in handles:
            h.remove()
