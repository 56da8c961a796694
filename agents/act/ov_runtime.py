"""OpenVINO: the fast CPU runtime of the ACT policy (extra ``[openvino]``: openvino, nncf).

Why OpenVINO and not onnxruntime (docs/act.md has the figures): on this
project's CPUs (Xeon with AMX) OpenVINO runs the ResNet18 + transformer graph
in bf16 and int8 on the AMX tiles through oneDNN, and converts the torch
module directly (``openvino.convert_model``, no ONNX export step); NNCF
quantises the converted graph post-training from a handful of frames.
onnxruntime's CPU provider has no bf16 convolution kernels and its int8 path
needs an ONNX export plus its own quantiser.

What happens, once per checkpoint:

1. the inference model (batch norms folded into the convolutions, zero
   latent) is traced into an OpenVINO graph whose inputs are the camera
   frame (uint8 NHWC at the model's size) and the raw 13-d state, and whose
   output is the raw action chunk -- normalisation included, one
   definition (:meth:`ACT.decode`);
2. for ``int8``: NNCF post-training quantisation calibrated on frames of the
   trials the checkpoint was trained on (``meta["train_trials"]``), then an
   accuracy check against torch fp32 on held-out frames (``val_trials``):
   a recipe (:data:`INT8_RECIPES`) whose worst frame exceeds
   :data:`CHECK_MARGIN` x :data:`ACCURACY_TOL_STD` is not used -- the next
   one is tried (backbone only), then bf16;
3. the graph is saved beside the checkpoint, in ``.openvino/`` next to the
   file, named by the hash of the checkpoint's weights
   (:func:`.checkpoint.weights_id`, recomputed from the loaded weights, so an
   edited file never meets a stale graph), the model input size, the
   precision and the OpenVINO version; later runs load it in a second.

At run time the compiled model is called with ``LATENCY`` hints, one stream
and the agent's thread count; bf16 (the ``INFERENCE_PRECISION_HINT``) only
where the CPU computes it natively.  One inference request, used under a
lock: safe from the control loop's worker thread.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import logging
import os
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from squeezelab.agents.act._torch import F, nn, torch
from squeezelab.agents.act.model import ACT
from squeezelab.agents.act.runtime import native_float

log = logging.getLogger(__name__)

HINT = "OpenVINO is not installed (pip install 'squeezelab[openvino]' for the fast CPU runtime)"
#: bump when the exported graph changes meaning (inputs, normalisation): old cache files are ignored
EXPORT_VERSION = 2
CACHE_DIR = ".openvino"
#: every precision offered must give actions within this many action stds of torch fp32
ACCURACY_TOL_STD = 0.05
CALIBRATION_FRAMES = 64
CHECK_FRAMES = 64
#: an int8 graph is kept only when its worst held-out frame is within this share of the tolerance: the
#: check sees a sample of frames, the margin stands for those it does not see
CHECK_MARGIN = 0.6
#: int8 recipes, tried in order until one passes the accuracy check: (name, node-name patterns kept in
#: float).  The decoder (10 query tokens) and the action head cost almost nothing but carry the output
#: scale, so the first recipe keeps them in bf16/fp32; the second quantises the backbone only.
INT8_RECIPES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("int8", (".*decoder.*", ".*action_head.*")),
    ("int8 backbone", (".*encoder.*", ".*decoder.*", ".*action_head.*", ".*_proj.*", ".*token_pos.*",
                       ".*query_pos.*")),
)


class OpenVINOError(RuntimeError):
    """The OpenVINO path cannot be used (conversion failed, accuracy missed); one line."""


def available() -> bool:
    """True when ``openvino`` (and, for int8, ``nncf``) can be imported."""
    return importlib.util.find_spec("openvino") is not None


def nncf_available() -> bool:
    return importlib.util.find_spec("nncf") is not None


class _Graph(nn.Module):
    """What is exported: (frame, raw state) -> raw action chunk, zero latent."""

    def __init__(self, model: ACT) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        m = self.model
        x = image.permute(0, 3, 1, 2).float() * m.pixel_scale + m.pixel_shift
        z = state.new_zeros(state.shape[0], m.spec.latent_dim)
        return m.unnormalise_actions(m.decode(x, m.normalise_state(state), z))


# ---------------------------------------------------------------------------
# Frames of the training data (int8 calibration, accuracy checks)
# ---------------------------------------------------------------------------


def regulation_frames(files: Sequence[str | Path], n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n`` (image, state) pairs from the regulation steps of ``files``, spread evenly.

    Images are uint8 (n, H, W, 3) at the camera's size, states float32 (n, 13).
    Files that are gone or unreadable are skipped; empty arrays when none is left.
    """
    from squeezelab.episodes import IMAGES, PHASE, PHASE_REGULATE, QPOS, TIME, EpisodeError, open_episode

    files = [Path(f) for f in files if Path(f).is_file()]
    if not files or n <= 0:
        return np.zeros((0, 1, 1, 3), np.uint8), np.zeros((0, 13), np.float32)
    per = max(1, -(-n // len(files)))
    rng = np.random.default_rng(seed)
    imgs, states = [], []
    for path in files:
        try:
            with open_episode(path) as f:
                t = f[TIME][...]
                mask = t >= 0
                if PHASE in f:
                    mask &= f[PHASE][...] == PHASE_REGULATE
                idx = np.flatnonzero(mask)
                if len(idx) == 0 or IMAGES not in f or QPOS not in f:
                    continue
                pick = np.unique(np.linspace(0, len(idx) - 1, per).round().astype(int))
                sel = np.sort(idx[pick])
                imgs.append(f[IMAGES][sel])
                states.append(np.asarray(f[QPOS][sel], np.float32))
        except (EpisodeError, OSError, KeyError):
            continue
    if not imgs:
        return np.zeros((0, 1, 1, 3), np.uint8), np.zeros((0, 13), np.float32)
    images, state = np.concatenate(imgs), np.concatenate(states)
    if len(images) > n:
        keep = np.sort(rng.choice(len(images), n, replace=False))
        images, state = images[keep], state[keep]
    return images, state


# ---------------------------------------------------------------------------
# The runtime
# ---------------------------------------------------------------------------


@dataclass
class ConversionReport:
    """What the cache file says about how its graph was made (written as JSON beside it)."""

    precision: str
    seconds: float
    recipe: str = ""
    calibration_frames: int = 0
    check_frames: int = 0
    max_err_std: float | None = None
    ok: bool = True
    note: str = ""


class OpenVINOPolicy:
    """A compiled OpenVINO graph of one checkpoint: ``predict(image, state) -> chunk (C, A)``.

    ``precision`` is what was asked for (``fp32``, ``bf16``, ``int8``);
    :attr:`precision` after construction is what runs (int8 may fall back to
    bf16 or fp32 when calibration data is missing or its accuracy check fails;
    the reason is in :attr:`note`).
    """

    def __init__(self, model: ACT, *, camera_hw: tuple[int, int], precision: str, threads: int,
                 key: str, cache_root: Path | None, train_files: Sequence[str] = (),
                 heldout_files: Sequence[str] = (), native_bf16: bool = False,
                 reference: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                 calibration_frames: int = CALIBRATION_FRAMES) -> None:
        if precision not in ("fp32", "bf16", "int8"):
            raise OpenVINOError(f"unknown OpenVINO precision {precision!r} (fp32, bf16 or int8)")
        import openvino as ov

        self._ov = ov
        self.model = model
        self.camera_hw = tuple(camera_hw)
        self.model_hw = tuple(model.spec.image_size)
        self.resize = self.camera_hw != self.model_hw
        self.state_dim = model.spec.state_dim
        self.threads = int(threads)
        self.native_bf16 = native_bf16
        self.key = key
        self.cache_root = cache_root
        self.note = ""
        self.reference = reference
        self.train_files = list(train_files)
        self.heldout_files = list(heldout_files)
        self.calibration_frames = calibration_frames
        self.report: ConversionReport | None = None
        self._lock = threading.Lock()
        #: the float precision of everything not quantised: bf16 only where the CPU has it natively
        self.float_precision = native_float(native_bf16) if precision == "int8" else precision
        self.precision = precision
        self.compiled = None
        if precision == "int8":
            try:
                self.compiled = self._compile_int8()
            except OpenVINOError as e:       # no int8 graph, or one the plugin cannot compile
                self.note = str(e)
                log.warning("%s; using %s", e, self.float_precision)
                self.precision = self.float_precision
        if self.compiled is None:
            self.compiled = self._compile(self._graph("fp32"), self.float_precision)
        self._request = self.compiled.create_infer_request()
        self._state = np.zeros((1, self.state_dim), np.float32)
        # warm-up: the first inference allocates and picks kernels
        self.predict(np.zeros((*self.camera_hw, 3), np.uint8), np.zeros(self.state_dim, np.float32))

    def _compile_int8(self) -> Any:
        """The int8 graph compiled (its float parts in :attr:`float_precision`), or OpenVINOError."""
        graph = self._graph("int8")
        try:
            return self._compile(graph, self.float_precision)
        except OpenVINOError as e:
            raise OpenVINOError(f"int8: {e}") from None

    # -- inputs ----------------------------------------------------------------------
    def _input_image(self, image: np.ndarray) -> np.ndarray:
        """The graph's image input for one camera frame (H, W, 3) uint8."""
        if not self.resize:
            return np.ascontiguousarray(image)[None]
        x = torch.from_numpy(np.ascontiguousarray(image))[None].permute(0, 3, 1, 2).float()
        x = F.interpolate(x, size=self.model_hw, mode="bilinear", align_corners=False, antialias=True)
        return x.permute(0, 2, 3, 1).contiguous().numpy()

    def predict(self, image: np.ndarray, state: np.ndarray) -> np.ndarray:
        """The raw action chunk (C, A) for one frame and state."""
        with self._lock:
            self._state[0] = np.asarray(state, np.float32).reshape(-1)
            self._request.infer([self._input_image(image), self._state], share_inputs=True)
            return np.array(self._request.get_output_tensor(0).data[0], dtype=np.float32)

    # -- graphs and the cache ----------------------------------------------------------
    def _cache_stem(self, kind: str) -> str:
        h, w = self.model_hw
        ver = self._ov.__version__.split("-")[0]
        return f"{self.key}-{h}x{w}-{kind}-e{EXPORT_VERSION}-ov{ver}"

    def _cached(self, kind: str) -> Any | None:
        if self.cache_root is None:
            return None
        stem = self._cache_stem(kind)            # has dots (the version): no Path.with_suffix
        xml, bin_, rep = (self.cache_root / f"{stem}{ext}" for ext in (".xml", ".bin", ".json"))
        if not (xml.is_file() and bin_.is_file()):
            return None
        try:
            report = ConversionReport(**json.loads(rep.read_text())) if rep.is_file() else None
            graph = self._ov.Core().read_model(str(xml))
        except Exception as e:  # noqa: BLE001 - a broken cache file is rebuilt, never fatal
            log.warning("ignoring unreadable OpenVINO cache %s (%s)", xml, str(e)[:120])
            return None
        if report is not None and not report.ok:
            raise OpenVINOError(f"int8 graph of this checkpoint failed its accuracy check before "
                                f"({report.note})")
        self.report = report
        return graph

    def _store(self, kind: str, graph: Any, report: ConversionReport) -> None:
        if self.cache_root is None:
            return
        stem = self._cache_stem(kind)
        tmp = self.cache_root / f".{stem}.{os.getpid()}.{threading.get_ident()}.tmp"
        try:
            self.cache_root.mkdir(parents=True, exist_ok=True)
            tmp.mkdir()
            self._ov.save_model(graph, str(tmp / "g.xml"), compress_to_fp16=False)
            (tmp / "g.json").write_text(json.dumps(report.__dict__), encoding="utf-8")
            # the .bin first: a reader only looks for the .xml once both exist
            os.replace(tmp / "g.bin", self.cache_root / f"{stem}.bin")
            os.replace(tmp / "g.json", self.cache_root / f"{stem}.json")
            os.replace(tmp / "g.xml", self.cache_root / f"{stem}.xml")
        except OSError as e:                 # read-only checkpoint folder: convert every time
            log.warning("cannot cache the OpenVINO graph in %s (%s)", self.cache_root, e.strerror or e)
        finally:
            if tmp.exists():
                for p in tmp.iterdir():
                    p.unlink()
                tmp.rmdir()

    def _convert(self) -> Any:
        h, w = self.model_hw
        ov = self._ov
        graph = _Graph(self.model).eval()
        img = torch.zeros((1, h, w, 3), dtype=torch.float32 if self.resize else torch.uint8)
        st = torch.zeros((1, self.state_dim))
        img_type = ov.Type.f32 if self.resize else ov.Type.u8
        try:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")          # the tracer's notes on constant shapes
                return ov.convert_model(graph, example_input=(img, st),
                                        input=[(ov.PartialShape([1, h, w, 3]), img_type),
                                               (ov.PartialShape([1, self.state_dim]), ov.Type.f32)])
        except Exception as e:  # noqa: BLE001 - reported in one line, the caller falls back to torch
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise OpenVINOError(f"OpenVINO could not convert the model ({first[:160]})") from None

    def _graph(self, kind: str) -> Any:
        graph = self._cached(kind)
        if graph is not None:
            return graph
        t0 = time.perf_counter()
        if kind == "fp32":
            graph = self._convert()
            report = ConversionReport("fp32", 0.0)
        else:
            graph, report = self._quantise()
        report.seconds = round(time.perf_counter() - t0, 2)
        self._store(kind, graph, report)
        self.report = report
        if not report.ok:
            raise OpenVINOError(report.note)
        return graph

    def _quantise(self) -> tuple[Any, ConversionReport]:
        if not nncf_available():
            raise OpenVINOError("int8 needs NNCF: pip install 'squeezelab[openvino]'")
        images, states = regulation_frames(self.train_files, self.calibration_frames, seed=1)
        if not len(images):
            raise OpenVINOError("int8 needs frames of the training trials to calibrate on, and none of "
                                "the checkpoint's training files is readable here")
        if images.shape[1:3] != self.camera_hw:
            raise OpenVINOError(f"the training frames are {images.shape[1]}x{images.shape[2]}, "
                                f"not the checkpoint's {self.camera_hw[0]}x{self.camera_hw[1]}")
        import nncf

        fp32 = self._graph("fp32")
        samples = [[self._input_image(im), s[None].astype(np.float32)] for im, s in zip(images, states)]
        nncf_log = logging.getLogger("nncf")
        level = nncf_log.level
        nncf_log.setLevel(logging.ERROR)
        report = ConversionReport("int8", 0.0)
        q = None
        try:
            for recipe, keep_float in INT8_RECIPES:
                try:
                    with contextlib.redirect_stdout(io.StringIO()):       # NNCF's progress bars
                        q = nncf.quantize(fp32, nncf.Dataset(samples), model_type=nncf.ModelType.TRANSFORMER,
                                          subset_size=len(samples),
                                          ignored_scope=nncf.IgnoredScope(patterns=list(keep_float), validate=False))
                except Exception as e:  # noqa: BLE001
                    first = (str(e).strip().splitlines() or [type(e).__name__])[0]
                    raise OpenVINOError(f"NNCF could not quantise the model ({first[:160]})") from None
                report = ConversionReport("int8", 0.0, recipe=recipe, calibration_frames=len(samples))
                try:
                    self._check(q, report)
                except OpenVINOError as e:          # e.g. the CPU plugin cannot compile this int8 graph
                    report.ok, report.note = False, str(e)
                if report.ok:
                    break
        finally:
            nncf_log.setLevel(level)
        return q, report

    def _check(self, graph: Any, report: ConversionReport) -> None:
        """Held-out frames: the quantised graph's actions vs torch fp32's, in action stds."""
        if self.reference is None:
            return
        files = self.heldout_files or self.train_files
        images, states = regulation_frames(files, CHECK_FRAMES, seed=7)
        if not len(images):
            report.note = "no held-out frames to check int8 against"
            return
        compiled = self._compile(graph, self.float_precision)   # as the int8 graph will run
        std = self.model.action_std.detach().abs().clamp(min=1e-12).numpy()
        worst = 0.0
        for im, s in zip(images, states):
            got = np.asarray(compiled([self._input_image(im), s[None].astype(np.float32)])[0])[0]
            ref = self.reference(im, s)
            worst = max(worst, float((np.abs(got - ref) / std).max()))
        report.check_frames, report.max_err_std = len(images), round(worst, 4)
        limit = CHECK_MARGIN * ACCURACY_TOL_STD
        if worst > limit:
            report.ok = False
            report.note = (f"int8 actions differ from fp32 by up to {worst:.3f} action std on {len(images)} "
                           f"held-out frames (accepted: {limit:.3f}, {CHECK_MARGIN:g} x the {ACCURACY_TOL_STD} "
                           f"tolerance)")

    def _compile(self, graph: Any, float_precision: str) -> Any:
        core = self._ov.Core()
        cfg = {"PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1, "INFERENCE_NUM_THREADS": self.threads,
               "INFERENCE_PRECISION_HINT": "bf16" if float_precision == "bf16" else "f32"}
        try:
            return core.compile_model(graph, "CPU", cfg)
        except Exception as e:  # noqa: BLE001 - e.g. a low-precision transformation the plugin cannot apply
            first = (str(e).strip().splitlines() or [type(e).__name__])[0]
            raise OpenVINOError(f"the OpenVINO CPU plugin could not compile the graph ({first[:160]})") from None

    def describe(self) -> str:
        extra = ""
        if self.precision == "int8" and self.report is not None and self.report.max_err_std is not None:
            extra = (f" ({self.report.recipe or 'int8'}; max error {self.report.max_err_std:.3f} action std on "
                     f"{self.report.check_frames} held-out frames)")
        return f"OpenVINO {self._ov.__version__.split('-')[0]} {self.precision}{extra}"
