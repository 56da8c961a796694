"""The ACT agent: a trained checkpoint behind the pure ``reset`` / ``act`` interface.

Every control step runs one forward pass and executes the first action of
the predicted chunk, as in the paper.  Temporal ensembling (ACT's
``--temporal_agg``) is an option: :class:`TemporalEnsembler` averages, for
the current step, every chunk that predicted it, with weights
``exp(-coeff * i)`` where ``i = 0`` is the oldest prediction (LeRobot's
online form).  Which steps hold predictions is counted explicitly, so an
action of exactly zero is a prediction like any other (the original's
``!= 0`` test treated it as "empty").

Inference is tuned for a CPU: ``torch.inference_mode``, channels-last
images (the camera's HWC frame *is* a channels-last tensor, no copy), frozen
batch norms folded into the convolutions they follow (exact, one pass less
per layer), a fixed thread count, bf16 autocast where the hardware has
native bf16, and optionally ``torch.compile`` with a fallback to eager mode.

A checkpoint knows the observation it was trained on (camera size, state
layout, control rate); :meth:`ACTAgent.check_rig` refuses a rig that
differs, with a one-line :class:`SpecMismatch`.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from squeezelab.agents.act._torch import nn, torch
from squeezelab.agents.act.checkpoint import Checkpoint, load_checkpoint
from squeezelab.agents.act.model import ACT, ModelSpec
from squeezelab.agents.act.resnet import BasicBlock, FrozenBatchNorm2d, ResNet18
from squeezelab.agents.act.runtime import autocast, default_threads, resolve_device, resolve_precision
from squeezelab.agents.base import Observation, TrialContext
from squeezelab.episodes import QPOS_NAMES

log = logging.getLogger(__name__)


class SpecMismatch(ValueError):
    """The checkpoint was trained on another observation than this rig gives; one line."""


class TemporalEnsembler:
    """Online temporal ensembling over overlapping action chunks.

    Keeps, for each of the next ``chunk`` steps, the weighted sum of the
    predictions made for it so far, their total weight and their count.  A
    new chunk ``a[0..C-1]`` (``a[j]`` for ``j`` steps ahead) adds
    ``exp(-coeff * count_j) * a[j]`` to step ``j``; the current step's average
    is returned and the window moves on by one step.
    """

    def __init__(self, coeff: float, chunk: int) -> None:
        if not math.isfinite(coeff):
            raise ValueError("temporal ensembling coefficient must be finite")
        self.coeff = float(coeff)
        self.chunk = int(chunk)
        self.reset()

    def reset(self) -> None:
        self._sum: np.ndarray | None = None
        self._weight = np.zeros(self.chunk, np.float64)
        self._count = np.zeros(self.chunk, np.int64)

    def update(self, actions: np.ndarray) -> np.ndarray:
        """Add a new chunk (C, A); return the ensembled action (A,) for the current step."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[0] != self.chunk:
            raise ValueError(f"expected a chunk of shape ({self.chunk}, A), got {actions.shape}")
        if self._sum is None:
            self._sum = np.zeros_like(actions)
        w = np.exp(-self.coeff * self._count)
        self._sum += w[:, None] * actions
        self._weight += w
        self._count += 1
        out = self._sum[0] / self._weight[0]
        self._sum = np.roll(self._sum, -1, axis=0)
        self._sum[-1] = 0.0
        self._weight = np.roll(self._weight, -1)
        self._weight[-1] = 0.0
        self._count = np.roll(self._count, -1)
        self._count[-1] = 0
        return out


# ---------------------------------------------------------------------------
# Building the inference model
# ---------------------------------------------------------------------------


def _fold(conv: nn.Conv2d, bn: FrozenBatchNorm2d) -> nn.Conv2d:
    """A convolution computing ``bn(conv(x))`` (frozen batch norm is affine: exact up to rounding)."""
    scale, shift = bn.scale_shift()
    fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, stride=conv.stride,
                      padding=conv.padding, dilation=conv.dilation, groups=conv.groups, bias=True)
    with torch.no_grad():
        fused.weight.copy_(conv.weight * scale.view(-1, 1, 1, 1))
        bias = shift if conv.bias is None else conv.bias * scale + shift
        fused.bias.copy_(bias)
    return fused


def fold_batch_norms(backbone: ResNet18) -> None:
    """Fold every frozen batch norm of ``backbone`` into the convolution before it, in place."""
    backbone.conv1 = _fold(backbone.conv1, backbone.bn1)
    backbone.bn1 = nn.Identity()  # type: ignore[assignment]
    for m in backbone.modules():
        if isinstance(m, BasicBlock):
            m.conv1, m.bn1 = _fold(m.conv1, m.bn1), nn.Identity()  # type: ignore[assignment]
            m.conv2, m.bn2 = _fold(m.conv2, m.bn2), nn.Identity()  # type: ignore[assignment]
            if m.downsample is not None:
                m.downsample = nn.Sequential(_fold(m.downsample[0], m.downsample[1]))


def model_from_checkpoint(ckpt: Checkpoint) -> ACT:
    """Rebuild the model from a checkpoint's spec and load its weights strictly."""
    spec = ModelSpec.from_dict(ckpt.meta["model_spec"])
    model = ACT(spec)
    try:
        model.load_state_dict(ckpt.weights, strict=True)
    except RuntimeError as e:
        first = str(e).splitlines()[1].strip() if len(str(e).splitlines()) > 1 else str(e)
        raise SpecMismatch(f"{ckpt.path}: weights do not fit the model it describes ({first[:160]})") from None
    return model


def prepare_for_inference(model: ACT, device: torch.device, fold_bn: bool = True) -> ACT:
    """An eval-mode copy on ``device``, batch norms folded, channels-last weights."""
    m = copy.deepcopy(model).eval()
    if fold_bn:
        fold_batch_norms(m.backbone)
    m = m.to(device)
    m.backbone.to(memory_format=torch.channels_last)
    for p in m.parameters():
        p.requires_grad_(False)
    return m


class ACTAgent:
    """``act(observation)`` -> relative gripper move (mm) from a trained ACT checkpoint."""

    name: ClassVar[str] = "act"
    privileged: ClassVar[bool] = False

    def __init__(self, model: ACT, meta: dict[str, Any], *, path: Path | None = None,
                 temporal_ensemble_coeff: float | None = None, precision: str = "auto",
                 threads: int | None = None, device: str = "cpu", compile: bool = False,
                 fold_bn: bool = True) -> None:
        self.meta = meta
        self.path = path
        self.device = resolve_device(device)
        self.precision = resolve_precision(precision, self.device)
        if self.device.type == "cpu":
            torch.set_num_threads(threads or default_threads())
        self.model = prepare_for_inference(model, self.device, fold_bn=fold_bn)
        self.spec: ModelSpec = self.model.spec
        obs = meta["observation"]
        self.camera_hw = (int(obs["image_height"]), int(obs["image_width"]))
        self.ensembler = (TemporalEnsembler(temporal_ensemble_coeff, self.spec.chunk_size)
                          if temporal_ensemble_coeff is not None else None)
        self.temporal_ensemble_coeff = temporal_ensemble_coeff
        self._forward = self._eager
        self.compiled = False
        if compile:
            self._try_compile()
        #: wall-clock seconds of each act() call (preprocessing + forward + postprocessing)
        self.latencies: list[float] = []
        self.last_chunk: np.ndarray | None = None

    # -- construction --------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | Path, **kw: Any) -> "ACTAgent":
        ckpt = load_checkpoint(path)
        return cls(model_from_checkpoint(ckpt), ckpt.meta, path=ckpt.path, **kw)

    @property
    def checkpoint_id(self) -> str:
        return str(self.meta.get("checkpoint_id", "?"))

    @property
    def trained_on(self) -> str:
        return str(self.meta.get("trained_on", "?"))

    # -- the observation spec ------------------------------------------------------
    def check_rig(self, cfg: Any) -> None:
        """Refuse a rig whose camera size, state layout or control rate differs from the training data's."""
        obs = self.meta["observation"]
        where = self.path or "checkpoint"
        cam = cfg.rig.camera
        h, w = self.camera_hw
        if cam.driver == "none":
            raise SpecMismatch(f"{where} needs a {h}x{w} wrist camera image; this rig has no camera")
        if (cam.height, cam.width) != (h, w):
            raise SpecMismatch(f"{where} was trained on {h}x{w} images; this rig's camera gives "
                               f"{cam.height}x{cam.width} (set rig.camera.height/width or retrain)")
        names = tuple(obs.get("state_names", ()))
        if names != QPOS_NAMES:
            raise SpecMismatch(f"{where} was trained on state {list(names)}; this version's state is "
                               f"{list(QPOS_NAMES)}")
        rate = obs.get("rate_hz")
        if rate is not None and not math.isclose(float(rate), cfg.protocol.rate_hz, rel_tol=1e-6):
            raise SpecMismatch(f"{where} was trained at {rate:g} Hz; this rig runs at {cfg.protocol.rate_hz:g} Hz")

    # -- the Agent interface -------------------------------------------------------
    def reset(self, context: TrialContext) -> None:
        if self.ensembler is not None:
            self.ensembler.reset()
        self.last_chunk = None

    def act(self, obs: Observation) -> float:
        t0 = time.perf_counter()
        chunk = self.predict_chunk(obs.image, obs.state)
        action = self.ensembler.update(chunk) if self.ensembler is not None else chunk[0]
        self.last_chunk = chunk
        self.latencies.append(time.perf_counter() - t0)
        return float(action[0])

    # -- inference ---------------------------------------------------------------------
    def predict_chunk(self, image: np.ndarray | None, state: np.ndarray) -> np.ndarray:
        """The raw action chunk (C, A) for one camera frame and state vector."""
        if image is None:
            raise ValueError("the ACT agent needs a camera image and got none")
        if image.shape != (*self.camera_hw, 3) or image.dtype != np.uint8:
            raise ValueError(f"expected a {self.camera_hw[0]}x{self.camera_hw[1]} uint8 RGB image, got "
                             f"{image.dtype} {image.shape}")
        x = torch.from_numpy(np.ascontiguousarray(image))[None].to(self.device)
        s = torch.from_numpy(np.asarray(state, dtype=np.float32).reshape(1, -1)).to(self.device)
        with torch.inference_mode(), autocast(self.device, self.precision):
            out = self._forward(x, s)
        return out[0].float().cpu().numpy()

    def _eager(self, x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return self.model.predict(x, s)

    def _try_compile(self) -> None:
        """torch.compile the forward pass; on any failure keep eager mode (logged)."""
        try:
            import torch._inductor.config as inductor_config

            h, w = self.camera_hw
            x = torch.zeros((1, h, w, 3), dtype=torch.uint8, device=self.device)
            s = torch.zeros((1, self.spec.state_dim), device=self.device)
            # freezing: weights become constants, prepacked for oneDNN (measured ~25 % faster on CPU)
            with inductor_config.patch(freezing=self.device.type == "cpu"), torch.inference_mode(), \
                    autocast(self.device, self.precision):
                compiled = torch.compile(self.model.predict, dynamic=False)
                ref = self.model.predict(x, s)
                got = compiled(x, s)
            if not torch.allclose(ref.float(), got.float(), atol=1e-3, rtol=1e-3):
                raise RuntimeError("compiled output differs from eager")
            self._forward = compiled
            self.compiled = True
        except Exception as e:  # noqa: BLE001 - compilation is an optimisation, never a failure
            log.warning("torch.compile failed (%s: %s); running eager", type(e).__name__, str(e)[:200])

    def latency_summary(self) -> dict[str, float]:
        """p50/p99/max of the act() wall-clock latencies so far, in ms."""
        if not self.latencies:
            return {}
        ms = np.asarray(self.latencies) * 1e3
        return {"n": float(len(ms)), "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                "max_ms": float(ms.max())}
