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

On a CPU the policy runs on OpenVINO when the ``[openvino]`` extra is
installed (``agents.act.runtime = "auto"``; :mod:`.ov_runtime`): the
checkpoint is converted once, int8-quantised by default (calibrated on its
own training frames and checked against fp32), and cached beside the
checkpoint.  ``auto`` then times the int8 graph, its float twin and torch on
this CPU and keeps the fastest (:attr:`ACTAgent.runtime_choice` says which and
why).  CUDA keeps torch.  :meth:`ACTAgent.episode_attrs` records the
runtime and precision that ran in every trial file.

``runs_off_loop``: the control loop calls :meth:`ACTAgent.act` from one
worker thread, so a forward pass never blocks the event loop; ``act`` and
``reset`` hold a lock, so they are safe from any one thread at a time.

A checkpoint knows the observation it was trained on (camera size, state
layout, control rate); :meth:`ACTAgent.check_rig` refuses a rig that
differs, with a one-line :class:`SpecMismatch`.
"""

from __future__ import annotations

import copy
import logging
import math
import threading
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from squeezelab.agents.act._torch import nn, torch
from squeezelab.agents.act.checkpoint import Checkpoint, load_checkpoint
from squeezelab.agents.act.model import ACT, ModelSpec
from squeezelab.agents.act.resnet import BasicBlock, FrozenBatchNorm2d, ResNet18
from squeezelab.agents.act.runtime import (
    RuntimeSetupError, autocast, cpu_native_bf16, default_threads, resolve_device, resolve_precision,
)
from squeezelab.agents.base import Observation, TrialContext
from squeezelab.episodes import QPOS_NAMES

log = logging.getLogger(__name__)

#: ``auto``'s timed probe (see :meth:`ACTAgent._keep_fastest`): untimed passes, then timed ones per candidate
PROBE_WARMUP = 2
PROBE_RUNS = 7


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


RUNTIMES = ("auto", "torch", "openvino")
PRECISIONS = ("auto", "fp32", "bf16", "int8")


def agent_options(act_cfg: Any) -> dict[str, Any]:
    """The ``ACTAgent`` keyword arguments that ``agents.act`` sets (runtime, precision, threads, compile).

    ``inference_precision = "auto"`` leaves the choice to the runtime: int8 on
    OpenVINO, ``precision``'s rule (bf16 where native) on torch.
    """
    inf = getattr(act_cfg, "inference_precision", "auto")
    return {"precision": act_cfg.precision if inf == "auto" and act_cfg.precision != "auto" else inf,
            "runtime": getattr(act_cfg, "runtime", "auto"), "threads": act_cfg.threads,
            "compile": act_cfg.compile, "temporal_ensemble_coeff": act_cfg.temporal_ensemble_coeff}


def _existing(files: list[str], datasets: list[dict[str, Any]]) -> list[str]:
    """Training files as recorded (maybe relative), found as given or in the recorded dataset folders."""
    out = []
    folders = [Path(d["path"]) for d in datasets if isinstance(d, dict) and d.get("path")]
    for f in files:
        p = Path(f)
        if p.is_file():
            out.append(str(p))
            continue
        for folder in folders:
            if (folder / p.name).is_file():
                out.append(str(folder / p.name))
                break
    return out


class ACTAgent:
    """``act(observation)`` -> relative gripper move (mm) from a trained ACT checkpoint.

    ``runtime``: ``auto`` (OpenVINO on a CPU when installed, else torch with a
    one-line hint in :attr:`runtime_note`), ``torch`` or ``openvino`` (an
    error when it is not installed or the device is CUDA).  ``precision``:
    ``auto``, ``fp32``, ``bf16`` or ``int8`` (OpenVINO only); after
    construction :attr:`precision` and :attr:`runtime` say what runs.
    """

    name: ClassVar[str] = "act"
    privileged: ClassVar[bool] = False
    #: the control loop runs act() in a worker thread (a forward pass never blocks the event loop)
    runs_off_loop: ClassVar[bool] = True
    #: what the policy sees: the wrist image, the fingertip, the opening (never the pressure)
    needs: ClassVar[tuple[str, ...]] = ("camera", "tactile", "gripper")
    p_init: str = "random"
    setpoint_offset: float = float("nan")

    def __init__(self, model: ACT, meta: dict[str, Any], *, path: Path | None = None,
                 temporal_ensemble_coeff: float | None = None, precision: str = "auto",
                 threads: int | None = None, device: str = "cpu", compile: bool = False,
                 fold_bn: bool = True, runtime: str = "torch") -> None:
        if runtime not in RUNTIMES:
            raise RuntimeSetupError(f"unknown ACT runtime {runtime!r} ({', '.join(RUNTIMES)})")
        if precision not in PRECISIONS:
            raise RuntimeSetupError(f"unknown ACT precision {precision!r} ({', '.join(PRECISIONS)})")
        self.meta = meta
        self.path = path
        self.device = resolve_device(device)
        self.threads = threads or default_threads()
        self.runtime_note = ""
        self.runtime = self._pick_runtime(runtime, precision)
        if self.runtime == "torch":
            if precision == "int8":
                raise RuntimeSetupError("int8 inference runs on OpenVINO only (agents.act.runtime = \"openvino\"; "
                                        "pip install 'squeezelab[openvino]')")
            self.precision = resolve_precision(precision, self.device)
        else:
            self.precision = precision if precision != "auto" else "int8"
        if self.device.type == "cpu":
            torch.set_num_threads(self.threads)
        obs = meta["observation"]
        self.camera_hw = (int(obs["image_height"]), int(obs["image_width"]))
        ckpt_key = None
        if self.runtime == "openvino":
            from squeezelab.agents.act.checkpoint import weights_id

            ckpt_key = weights_id(model.state_dict())        # the cache key: the weights actually loaded
        self.model = prepare_for_inference(model, self.device, fold_bn=fold_bn)
        self.spec: ModelSpec = self.model.spec
        self.ensembler = (TemporalEnsembler(temporal_ensemble_coeff, self.spec.chunk_size)
                          if temporal_ensemble_coeff is not None else None)
        self.temporal_ensemble_coeff = temporal_ensemble_coeff
        self._forward = self._eager
        self.compiled = False
        self._ov = None
        self._lock = threading.Lock()
        #: what ``auto`` chose and why (the timed candidates), "" when nothing was left to choose
        self.runtime_choice = ""
        if self.runtime == "openvino":
            try:
                self._start_openvino(ckpt_key or "model")
            except RuntimeSetupError as e:
                if runtime != "auto" or precision == "int8":
                    raise
                self.runtime_note = f"{e}; running on torch"     # auto: torch runs what OpenVINO cannot
                log.warning("%s", self.runtime_note)
                self.runtime, self.precision = "torch", resolve_precision(precision, self.device)
        if self.runtime == "openvino" and (runtime == "auto" or precision == "auto"):
            self._keep_fastest(runtime, precision, ckpt_key or "model")
        if self.runtime == "torch" and compile:
            self._try_compile()
        #: wall-clock seconds of each act() call (preprocessing + forward + postprocessing)
        self.latencies: list[float] = []
        self.last_chunk: np.ndarray | None = None
        if self._ov is None:        # the first pass allocates and picks kernels: not on the first control step
            self.predict_chunk(np.zeros((*self.camera_hw, 3), np.uint8), np.zeros(self.spec.state_dim, np.float32))

    # -- construction --------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | Path, **kw: Any) -> "ACTAgent":
        ckpt = load_checkpoint(path)
        return cls(model_from_checkpoint(ckpt), ckpt.meta, path=ckpt.path, **kw)

    def _pick_runtime(self, runtime: str, precision: str) -> str:
        from squeezelab.agents.act import ov_runtime

        if runtime == "torch":
            return "torch"
        if self.device.type != "cpu":
            if runtime == "openvino":
                raise RuntimeSetupError("agents.act.runtime = \"openvino\" is for CPUs; CUDA runs on torch")
            return "torch"
        if ov_runtime.available():
            return "openvino"
        if runtime == "openvino" or precision == "int8":
            raise RuntimeSetupError(ov_runtime.HINT)
        self.runtime_note = f"{ov_runtime.HINT}; running on torch"
        log.warning("%s", self.runtime_note)
        return "torch"

    def _make_openvino(self, key: str, precision: str) -> Any:
        from squeezelab.agents.act import ov_runtime

        def reference(image: np.ndarray, state: np.ndarray) -> np.ndarray:
            x = torch.from_numpy(np.ascontiguousarray(image))[None]
            s = torch.from_numpy(np.asarray(state, np.float32).reshape(1, -1))
            with torch.inference_mode():
                return self.model.predict(x, s)[0].float().numpy()

        meta = self.meta
        datasets = meta.get("datasets", [])
        try:
            return ov_runtime.OpenVINOPolicy(
                self.model, camera_hw=self.camera_hw, precision=precision, threads=self.threads, key=key,
                cache_root=(self.path.parent / ov_runtime.CACHE_DIR) if self.path else None,
                train_files=_existing(list(meta.get("train_trials", [])), datasets),
                heldout_files=_existing(list(meta.get("val_trials", [])), datasets),
                native_bf16=cpu_native_bf16(), reference=reference)
        except ov_runtime.OpenVINOError as e:
            raise RuntimeSetupError(str(e)) from None

    def _start_openvino(self, key: str) -> None:
        self._ov = self._make_openvino(key, self.precision)
        self.precision = self._ov.precision
        if self._ov.note:
            self.runtime_note = self._ov.note

    def _keep_fastest(self, runtime: str, precision: str, key: str) -> None:
        """``auto``: time every way this request allows to run the checkpoint and keep the fastest.

        Which is fastest depends on the CPU and the image size, not on a rule: on an AVX2 CPU without
        AMX or VNNI an int8 graph can be slower than the fp32 one (72x96 on an EPYC: int8 29 ms, fp32
        18 ms), and at 340x480 torch fp32 beats OpenVINO fp32 (361 vs 559 ms).  The candidates: the
        OpenVINO graph picked so far (int8 when it passed its accuracy check), its float graph when that
        was int8 and the precision is ``auto``, and torch when the runtime is ``auto`` and the precision
        not int8.  Each runs :data:`PROBE_WARMUP` passes, then :data:`PROBE_RUNS` timed ones, taken in
        turn so a load change hits every candidate alike; the lowest median wins.  The OpenVINO graphs
        passed their accuracy check against torch fp32, and torch runs as ``runtime = "torch"`` would,
        so the choice changes the speed, not the policy beyond that tolerance.
        """
        assert self._ov is not None
        candidates: list[tuple[str, Any, str]] = [(self._ov.describe(), self._ov, self._ov.precision)]
        if precision == "auto" and self._ov.precision == "int8":
            float_prec = self._ov.float_precision           # the int8 graph's float twin
            try:
                fp = self._make_openvino(key, float_prec)
                candidates.append((fp.describe(), fp, fp.precision))
            except RuntimeSetupError as e:
                log.warning("auto runtime: no %s OpenVINO graph to compare (%s)", float_prec, e)
        if runtime == "auto" and precision != "int8":
            tprec = resolve_precision(precision, self.device)
            candidates.append((f"torch {tprec}", None, tprec))
        if len(candidates) < 2:
            return
        image = np.zeros((*self.camera_hw, 3), np.uint8)
        state = np.zeros(self.spec.state_dim, np.float32)

        def one_pass(ov: Any, prec: str) -> float:
            t0 = time.perf_counter()
            if ov is not None:
                ov.predict(image, state)
            else:
                self._torch_chunk(image, state, prec)
            return time.perf_counter() - t0

        times: list[list[float]] = [[] for _ in candidates]
        for k in range(PROBE_WARMUP + PROBE_RUNS):
            for i, (_, ov, prec) in enumerate(candidates):
                dt = one_pass(ov, prec)
                if k >= PROBE_WARMUP:
                    times[i].append(dt)
        medians = [float(np.median(t)) * 1e3 for t in times]
        best = int(np.argmin(medians))
        name, ov, prec = candidates[best]
        self._ov = ov
        self.runtime = "openvino" if ov is not None else "torch"
        self.precision = prec
        others = ", ".join(f"{n} {m:.1f} ms" for j, (n, m) in enumerate(zip((c[0] for c in candidates), medians))
                           if j != best)
        self.runtime_choice = f"auto: {name} at {medians[best]:.1f} ms a step, the fastest here (then {others})"
        log.info("%s", self.runtime_choice)

    @property
    def checkpoint_id(self) -> str:
        return str(self.meta.get("checkpoint_id", "?"))

    @property
    def trained_on(self) -> str:
        return str(self.meta.get("trained_on", "?"))

    def describe(self) -> str:
        """One phrase: runtime and precision, e.g. ``OpenVINO 2026.5.0 int8`` or ``torch bf16``."""
        if self._ov is not None:
            return self._ov.describe()
        return f"torch {self.precision}" + (" (torch.compile)" if self.compiled else "")

    def episode_attrs(self) -> dict[str, Any]:
        """The attributes every trial file of a rollout carries (scoring groups on ``trained_on``)."""
        return {
            "checkpoint_id": self.checkpoint_id,
            "checkpoint_path": str(self.path.resolve()) if self.path else "",
            "trained_on": self.trained_on,
            "trained_datasets": ",".join(self.meta.get("dataset_ids", [])),
            "temporal_ensemble_coeff": "none" if self.temporal_ensemble_coeff is None
            else float(self.temporal_ensemble_coeff),
            "policy_runtime": self.runtime,
            "policy_precision": self.precision,
            "policy_runtime_detail": self.describe(),
            "policy_runtime_choice": self.runtime_choice or "as configured",
        }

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
        with self._lock:
            if self.ensembler is not None:
                self.ensembler.reset()
            self.last_chunk = None

    def act(self, obs: Observation) -> float:
        with self._lock:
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
        if self._ov is not None:
            return self._ov.predict(image, state)
        return self._torch_chunk(image, state, self.precision)

    def _torch_chunk(self, image: np.ndarray, state: np.ndarray, precision: str) -> np.ndarray:
        x = torch.from_numpy(np.ascontiguousarray(image))[None].to(self.device)
        s = torch.from_numpy(np.asarray(state, dtype=np.float32).reshape(1, -1)).to(self.device)
        with torch.inference_mode(), autocast(self.device, precision):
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
