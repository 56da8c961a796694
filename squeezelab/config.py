"""Configuration: the top-level sections (rig, simulator, protocol, safety, agents, episodes) and the loader.

Layers, later wins:

1. the defaults written in these models -- they *are* the simulated rig, so
   every command runs out of the box;
2. one TOML file (``--config FILE``; without it the shipped
   ``data/rigs/sim.toml``);
3. command-line flags (``--seed``, ``--realtime``, ``--set section.key=value``, ...).

An unknown key or a bad value is a :class:`ConfigError` whose message is one
line naming the key and the file; the CLI prints it and exits with code 2.

Each ``[rig.<kind>]`` table is the settings of one driver, chosen by its
``driver`` key.  Those settings live beside each driver and are registered
once (:mod:`squeezelab.registry`); :class:`RigConfig` is built from that
registry.  The simulator's parameters are in :mod:`squeezelab.sim.params`.

Configs are plain data: TOML in, JSON/TOML out.  Nothing here ever unpickles.

(Longer than most modules on purpose: it is the loader and the schema of the
top-level sections -- ACTConfig alone is a hundred lines of documented settings.)
"""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Iterable, Literal, Union

from pydantic import Field, PrivateAttr, ValidationError, create_model, field_validator, model_validator

from squeezelab import paper, registry
from squeezelab.registry import KINDS, DriverSpec
from squeezelab.settings import (
    ConfigError, Finite, Fraction, Pair, Strict, describe_value, range_at,
)
from squeezelab.sim.params import (
    BottleConfig, DeviceModelsConfig, HandModelConfig, LiquidConfig, OperatorModelConfig, SimConfig,
)
from squeezelab.toml_writer import dump_toml

__all__ = [
    "ACTConfig", "AgentsConfig", "BottleConfig", "Config", "ConfigError", "ConstantConfig", "DeviceModelsConfig",
    "EpisodesConfig", "HandModelConfig", "LiquidConfig", "ManualConfig", "OperatorModelConfig", "PIConfig",
    "ProtocolConfig", "RigConfig", "SafetyConfig", "SimConfig", "Strict", "TeleopConfig", "bottle_presets",
    "config_from_json", "default_rig_path", "format_validation_error", "load_config", "preset_label", "shipped_rig", "with_bottle_preset",
]

#: A loose grasp this much wider than the bottle no longer touches it (the simulator's
#: ``BottleWorld.held``); one this much narrower squeezes it before the trial starts.
GRASP_MAX_GAP_MM = 3.0
GRASP_MAX_PRESS_MM = 2.0
#: The largest seed: it is stored as a signed 64-bit integer (the trial files' attributes, torch's
#: generator); numpy refuses a negative one.
SEED_MAX = 2**63 - 1


# ---------------------------------------------------------------------------
# Rig: which driver serves each device (one table per kind, from the registry)
# ---------------------------------------------------------------------------


class _RigBase(Strict):
    """The rig: one ``[rig.<kind>]`` table per kind of device (``driver = ...`` and its settings)."""

    name: str = "sim"
    clock: Literal["auto", "virtual", "realtime"] = Field(
        "auto", description="auto: virtual when every device used is simulated and nobody is in the loop, else real time"
    )
    refill: Literal["auto", "prompt"] = Field(
        "auto", description="auto: the simulator refills a simulated bottle; prompt: ask the operator"
    )
    rt_priority: int = Field(
        0, ge=0, le=99,
        description="SCHED_FIFO priority of the control thread on the real-time clock (0: normal; needs root or CAP_SYS_NICE)",
    )

    def section(self, kind: str) -> Strict:
        return getattr(self, kind)

    def drivers(self) -> dict[str, str]:
        return {k: getattr(self, k).driver for k in KINDS}

    def specs(self, kinds: Iterable[str] | None = None) -> dict[str, DriverSpec]:
        """The registered driver of each of ``kinds`` (default: every kind), in :data:`KINDS` order."""
        wanted = KINDS if kinds is None else tuple(kinds)
        return {k: registry.spec_of(getattr(self, k)) for k in KINDS if k in wanted}

    def unset_settings(self, kinds: Iterable[str] | None = None) -> list[str]:
        """Dotted names (``rig.arm.host``) of required settings left unset, for ``kinds`` (default: all)."""
        out = []
        for k in (KINDS if kinds is None else kinds):
            out += [f"rig.{k}.{name}" for name in getattr(self, k).unset()]
        return out

    def simulated(self, kinds: Iterable[str] | None = None) -> bool:
        """True when every device of ``kinds`` that is used is simulated."""
        return not any(s.real for s in self.specs(kinds).values())

    @property
    def all_sim(self) -> bool:
        return self.simulated()

    def realtime_for(self, kinds: Iterable[str] | None = None) -> bool:
        """Whether a rig of ``kinds`` runs on the real-time clock: always with a real device or a
        person in the loop (the keyboard trigger, the person's hand); ``clock`` decides otherwise."""
        specs = {k: s for k, s in self.specs(kinds).items() if s.used}
        need = [f"{k} ({s.name})" for k, s in specs.items() if s.real or s.realtime]
        if self.clock == "virtual" and need:
            raise ConfigError(
                "rig.clock = 'virtual' needs every device simulated and nobody in the loop; not so: " + ", ".join(need)
            )
        if self.clock == "auto":
            return bool(need)
        return self.clock == "realtime"

    @property
    def realtime(self) -> bool:
        return self.realtime_for()


def _device_field(kind: str) -> tuple[Any, Any]:
    specs = list(registry.drivers(kind).values())
    types = tuple(s.config for s in specs)
    ann = Annotated[Union[types], Field(discriminator="driver")] if len(types) > 1 else types[0]  # type: ignore[valid-type]
    default = registry.default_driver(kind).config
    return ann, Field(default_factory=default, description=f"driver: {' | '.join(s.name for s in specs)}")


RigConfig = create_model(  # type: ignore[call-overload]
    "RigConfig", __base__=_RigBase, __module__=__name__, __doc__=_RigBase.__doc__,
    **{kind: _device_field(kind) for kind in KINDS},
)


# ---------------------------------------------------------------------------
# Protocol, safety, agents, episodes
# ---------------------------------------------------------------------------


#: The widest opening any setting may name (mm): wider than any parallel gripper that holds a
#: squeeze bottle (the EGK 40 opens 83 mm); a bottle wider than this is not squeezed by one.
MAX_OPENING_MM = 1000.0
#: Pressures relative to P_rest (Pa): one bar either way is beyond what a squeeze bottle's walls
#: hold (and the vacuum below), yet inside the MS5803-14BA's 14 bar.
MAX_RELATIVE_PA = 100_000.0
#: One day (s): the longest a trial, a wait or a timeout could sensibly last.
DAY_S = 86_400.0


class ProtocolConfig(Strict):
    rate_hz: Finite(ge=1, le=1000) = Field(
        paper.CONTROL_HZ, description="control loop rate (Hz); 1 Hz cannot regulate a squeeze, above 1 kHz outruns every "
                          "sensor of the rig (the pressure streams at 50 Hz) and the trial writer")
    squeeze_speed_mm_s: Finite(gt=0, le=200) = Field(
        paper.SQUEEZE_SPEED_MM_S, description="closing speed to P_init (mm/s); 200 mm/s is faster than any small electric gripper")
    s_max_g: Finite(gt=0, le=10_000) = Field(
        paper.S_MAX_G, description="the trial ends at this scale weight (g); 10 kg is beyond a lab scale for drops")
    max_duration_s: Finite(gt=0, le=DAY_S) = Field(60.0, description="longest trial (s); at most a day")
    p_init: Literal["random", "rest"] = Field(
        "random", description="random: uniform in p_init_window_pa around P_rest; rest: start from P_rest"
    )
    p_init_window_pa: Pair(ge=-MAX_RELATIVE_PA, le=MAX_RELATIVE_PA) = Field(
        (-paper.P_INIT_WINDOW_PA / 2, paper.P_INIT_WINDOW_PA / 2),
        description="[low, high] Pa around P_rest; at most 1 bar either way")
    grasp_width_mm: Finite(gt=0, le=MAX_OPENING_MM) | None = Field(
        None, description="opening of the loose grasp; unset: the bottle's diameter + grasp_clearance_mm "
                          "(read it as Config.grasp_width_mm); checked against the bottle")
    grasp_clearance_mm: Finite(ge=0, le=GRASP_MAX_GAP_MM) = Field(
        0.5, description="the loose grasp is this much wider than the bottle (wider no longer touches it)")
    open_width_mm: Finite(gt=0, le=MAX_OPENING_MM) = Field(
        80.0, description="open, to take or leave the bottle; wider than the grasp")
    settle_s: Finite(ge=0, le=3600) = Field(3.0, description="wait after inverting before reading P_rest (s)")
    average_s: Finite(gt=0, le=600) = Field(0.5, description="averaging window for P_rest and P_upright (s)")
    equalise_s: Finite(ge=0, le=3600) = Field(1.5, description="upright wait for the air to equalise (s)")
    empty_threshold_pa: Finite(gt=0, le=MAX_RELATIVE_PA) = Field(
        100.0, description="inverted - upright below this: empty (Pa)")
    record_squeeze: bool = Field(True, description="record the squeeze to P_init (negative /time)")
    fault_wait_s: Finite(gt=0, le=DAY_S) = Field(
        600.0, description="after a fault, wait this long for the sensors, then end the run (s; at most a day)")

    @field_validator("p_init_window_pa")
    @classmethod
    def _window(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] <= v[1]:
            raise ValueError("p_init_window_pa must be [low, high] with low <= high")
        return v


class SafetyConfig(Strict):
    """Limits that hold whatever the agent says (enforced in the gripper layer)."""

    w_min_mm: Finite(gt=0, le=MAX_OPENING_MM) = Field(
        paper.W_MIN_MM, description="minimum opening W_min; also a stop condition (narrower than the grasp)")
    max_step_mm: Finite(gt=0, le=100) = Field(
        0.6, description="largest move per control cycle (mm); 100 mm is more than a gripper's stroke")
    max_speed_mm_s: Finite(gt=0, le=1000) = Field(
        20.0, description="largest gripper speed (mm/s); 1 m/s is beyond any gripper")


class PIConfig(Strict):
    """u[k] = Kp e[k] + I[k],  I[k] = alpha I[k-1] + Ki Ts e[k],  e = P - setpoint (Pa),
    u = change of opening (mm): positive opens."""

    # The signs are the loop's: a negative gain closes when the pressure is too high (the trial runs
    # away or stalls).  The upper ends are far above any tuned gain (4e-4 mm/Pa): 0.1 mm/Pa moves the
    # gripper 2 mm on the sensor's 20 Pa noise, already beyond safety.max_step_mm.
    kp_mm_pa: Finite(ge=0, le=0.1) = Field(4.0e-4, description="proportional gain (mm/Pa), >= 0")
    ki_mm_pa_s: Finite(ge=0, le=1) = Field(2.0e-3, description="integral gain (mm/(Pa s)), >= 0")
    alpha: Fraction = Field(0.95, description="integral back-off per step (1: none)")
    setpoint_offset_pa: Finite(gt=0, le=MAX_RELATIVE_PA) = Field(
        paper.SETPOINT_OFFSET_PA, description="setpoint above P_rest (Pa); at P_rest or below nothing flows")

    @model_validator(mode="after")
    def _some_gain(self) -> "PIConfig":
        if self.kp_mm_pa == 0 and self.ki_mm_pa_s == 0:
            raise ValueError("agents.pi: kp_mm_pa and ki_mm_pa_s are both 0: the controller would never move")
        return self


class ConstantConfig(Strict):
    speed_mm_s: Finite(gt=0, le=200) = Field(
        0.6, description="closing speed, mm/s (0 never squeezes, negative opens; 200 mm/s: faster than any gripper)")
    p_init: Literal["random", "rest"] = Field("rest", description="constant squeezing starts from rest")


class ACTConfig(Strict):
    """The ACT policy (agents/act): architecture, loss, optimiser, training schedule, inference.

    Architecture and optimiser defaults are the original ACT's and LeRobot's
    (width 512, 8 heads, feed-forward 3200, 4 encoder layers, latent 32,
    dropout 0.1, kl_weight 10, AdamW lr 1e-5 for transformer and backbone,
    weight decay 1e-4) except the chunk (10 steps = 0.6 s at 15 Hz, as in the
    paper) and the decoder depth: 1 layer, as in LeRobot, because the original
    stacks 7 but only ever uses the first one's output (tonyzhaozh/act#25).
    ``steps`` and ``batch_size`` are sized for a 2-core CPU at the simulator's
    72x96 images (docs/act.md).
    """

    # observation and action
    # The sizes' upper ends are far above what fits a GPU's memory, yet stop a typo (1e9 layers)
    # before a run allocates: 16k wide, 256 heads, 64 layers, images of 4096 px a side.
    chunk_size: int = Field(paper.ACT_CHUNK, ge=1, le=1000, description="actions predicted per forward pass")
    image_size: tuple[Annotated[int, Field(ge=16, le=4096)], Annotated[int, Field(ge=16, le=4096)]] | None = Field(
        None, description="model input [height, width], each 16..4096 px; None: the camera's own size (no resizing)")
    # architecture
    dim_model: int = Field(512, ge=8, le=16384)
    n_heads: int = Field(8, ge=1, le=256)
    dim_feedforward: int = Field(3200, ge=1, le=65536)
    n_encoder_layers: int = Field(4, ge=1, le=64)
    n_decoder_layers: int = Field(1, ge=1, le=64, description="1 as LeRobot: the original's 7 were never used (act#25)")
    n_vae_encoder_layers: int = Field(4, ge=1, le=64)
    latent_dim: int = Field(32, ge=1, le=4096)
    use_vae: bool = True
    drop_inputs: tuple[Literal["image", "tactile", "opening"], ...] = Field(
        (), description="input ablation: inputs the policy never sees (zeroed after normalisation, in training "
                        "and inference), e.g. [\"image\"]")
    dropout: Finite(ge=0, lt=1) = Field(0.1, description="dropout rate; 1 would drop every activation")
    pre_norm: bool = False
    # loss and optimiser
    # An AdamW learning rate above 1 (or a weight decay above 10) diverges in the first step.
    kl_weight: Finite(ge=0, le=1e6) = 10.0
    lr: Finite(gt=0, le=1) = 1e-5
    lr_backbone: Finite(ge=0, le=1) = Field(1e-5, description="0 freezes the backbone")
    weight_decay: Finite(ge=0, le=10) = 1e-4
    grad_clip_norm: Finite(ge=0, le=1e6) = Field(10.0, description="max gradient norm; 0 = no clipping")
    # training schedule (1e8 steps is years on any machine)
    steps: int = Field(2500, ge=1, le=100_000_000,
                       description="optimiser steps (sized for ~32 min on 2 CPU cores at 72x96)")
    batch_size: int = Field(8, ge=1, le=65536)
    val_fraction: Finite(ge=0, lt=1) = Field(
        0.2, description="share of trials held out for validation (below 1: some must train)")
    val_every: int = Field(250, ge=1, le=100_000_000, description="steps between validations (and best.pt)")
    val_batches: int = Field(8, ge=1, le=1_000_000, description="batches per validation (fixed samples)")
    save_every: int = Field(500, ge=1, le=100_000_000, description="steps between last.pt saves")
    seed: int = Field(0, ge=0, le=SEED_MAX, description="0..2^63-1: numpy refuses a negative seed; files keep it as int64")
    std_floor: Finite(gt=0, le=1e6) = Field(1e-2, description="lower bound of the normalisation std (as ACT)")
    precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto", description="auto: bf16 autocast where the hardware has native bf16, else fp32")
    calibrate_backbone: bool = Field(
        True, description="without pretrained weights: set the frozen batch norms from training images")
    cache_images_mb: Finite(ge=0, le=16_777_216) = Field(
        4096.0, description="hold the training images in memory up to this size (MB; at most 16 TB), "
                            "else read per sample")
    # inference
    temporal_ensemble_coeff: Finite(ge=-10, le=10) | None = Field(
        None, description="None: first action of each chunk (the paper); else exp(-coeff*i) ensembling "
                          "(ACT: 0.01; |coeff| 10 already weighs one action alone)")
    threads: int | None = Field(None, ge=1, le=4096,
                                description="inference threads (torch or OpenVINO); None: all cores")
    compile: bool = Field(False, description="torch.compile the inference model (falls back if it fails)")
    runtime: Literal["auto", "torch", "openvino"] = Field(
        "auto", description="auto: on a CPU with the [openvino] extra, the fastest of OpenVINO and torch, "
                            "timed at start; else torch; CUDA always runs torch")
    inference_precision: Literal["auto", "fp32", "bf16", "int8"] = Field(
        "auto", description="auto: int8 on OpenVINO (checked against fp32 on held-out frames, bf16/fp32 if it "
                            "misses; kept only if faster than the float graph), `precision`'s rule on torch; int8 "
                            "needs OpenVINO")

    @model_validator(mode="after")
    def _shapes(self) -> "ACTConfig":
        if self.dim_model % self.n_heads:
            raise ValueError(f"dim_model {self.dim_model} must be a multiple of n_heads {self.n_heads}")
        if self.dim_model % 4:
            raise ValueError("dim_model must be a multiple of 4 (2-D sine position embedding)")
        return self

    @classmethod
    def tiny(cls, **overrides: Any) -> "ACTConfig":
        """A very small model and schedule for tests and smoke runs (seconds on a CPU)."""
        base: dict[str, Any] = dict(
            dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1,
            n_vae_encoder_layers=1, latent_dim=4, steps=20, batch_size=4, val_every=10, val_batches=2,
            save_every=10, dropout=0.0, lr=1e-3, lr_backbone=1e-4,
        )
        base.update(overrides)
        return cls(**base)


class TeleopConfig(Strict):
    """Teleoperation: the Gello trigger maps linearly to the opening, released (0) = the loose
    grasp (Config.grasp_width_mm), fully squeezed (1) = W_min (safety.w_min_mm).  Who squeezes
    the trigger is the trigger's driver (rig.trigger.driver)."""

    p_init: Literal["random", "rest"] = Field(
        "rest", description="rest: no automatic squeeze to P_init -- the operator starts each trial (the paper)")


class ManualConfig(Strict):
    """Manual trials: people squeeze the instrumented bottle by hand (protocols/manual.py)."""

    trial_s: Finite(gt=0, le=3600) = Field(paper.MANUAL_TRIAL_S, description="length of one manual trial (s; at most an hour)")
    people: int = Field(paper.MANUAL_PEOPLE, ge=1, le=1000, description="people, each with a full bottle, when --people is not given")
    poll_s: Finite(gt=0, le=0.5) = Field(
        0.05, description="how often the recorder collects the bottle's notifications (s)")

    @model_validator(mode="after")
    def _poll_inside_trial(self) -> "ManualConfig":
        if self.poll_s >= self.trial_s:
            raise ValueError(f"agents.manual.poll_s ({self.poll_s:g} s) must be shorter than trial_s "
                             f"({self.trial_s:g} s)")
        return self


class AgentsConfig(Strict):
    pi: PIConfig = Field(default_factory=PIConfig)
    constant: ConstantConfig = Field(default_factory=ConstantConfig)
    act: ACTConfig = Field(default_factory=ACTConfig)
    teleop: TeleopConfig = Field(default_factory=TeleopConfig)
    manual: ManualConfig = Field(default_factory=ManualConfig)


class EpisodesConfig(Strict):
    image_compression: Literal["none", "lzf", "gzip"] = "lzf"
    flush_every: int = Field(150, ge=1, le=1_000_000,
                             description="control steps buffered before a write (150 = 10 s; 1e6: a day at 15 Hz)")
    flush_s: Finite(gt=0, le=60) = Field(
        1.0, description="... or this many seconds of wall time, whichever comes first: what a killed run can lose")


class Config(Strict):
    seed: int = Field(0, ge=0, le=SEED_MAX, description="0..2^63-1: numpy refuses a negative seed; files keep it as int64")
    rig: RigConfig = Field(default_factory=RigConfig)  # type: ignore[valid-type]
    sim: SimConfig = Field(default_factory=SimConfig)
    protocol: ProtocolConfig = Field(default_factory=ProtocolConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    agents: AgentsConfig = Field(default_factory=AgentsConfig)
    episodes: EpisodesConfig = Field(default_factory=EpisodesConfig)
    #: where the config came from (the TOML file), for messages; not part of the saved config
    _source: str = PrivateAttr("the defaults")

    @property
    def source(self) -> str:
        return self._source

    def __eq__(self, other: object) -> bool:
        # Two configs are equal when their settings are; where they were read from is not a setting.
        return isinstance(other, Config) and self.model_dump() == other.model_dump()

    __hash__ = None  # type: ignore[assignment]

    @property
    def grasp_width_mm(self) -> float:
        """The opening of the loose grasp of the bottle (mm): ``protocol.grasp_width_mm`` when set,
        else the bottle's diameter (``sim.bottle.diameter_mm``) + ``protocol.grasp_clearance_mm``.

        The one place the grasp is worked out: the protocol grasps at it and the
        teleop mapping starts from it."""
        p = self.protocol
        if p.grasp_width_mm is not None:
            return p.grasp_width_mm
        return self.sim.bottle.diameter_mm + p.grasp_clearance_mm

    @model_validator(mode="after")
    def _grasp_fits_the_bottle(self) -> "Config":
        d = self.sim.bottle.diameter_mm
        w = self.grasp_width_mm
        if self.protocol.grasp_width_mm is not None:
            if w > d + GRASP_MAX_GAP_MM:
                raise ValueError(
                    f"protocol.grasp_width_mm = {w:g} mm would not touch the {d:g} mm bottle (sim.bottle.diameter_mm): "
                    f"at most {d + GRASP_MAX_GAP_MM:g} mm, or leave it unset to follow the bottle")
            if w < d - GRASP_MAX_PRESS_MM:
                raise ValueError(
                    f"protocol.grasp_width_mm = {w:g} mm would crush the {d:g} mm bottle (sim.bottle.diameter_mm) "
                    f"before the trial: at least {d - GRASP_MAX_PRESS_MM:g} mm, or leave it unset to follow the bottle")
        if w <= self.safety.w_min_mm:
            raise ValueError(f"the grasp ({w:g} mm, for the {d:g} mm bottle) must be wider than "
                             f"safety.w_min_mm ({self.safety.w_min_mm:g} mm)")
        if self.protocol.open_width_mm <= w:
            raise ValueError(f"protocol.open_width_mm ({self.protocol.open_width_mm:g} mm) must be wider than the "
                             f"grasp ({w:g} mm, for the {d:g} mm bottle)")
        if registry.spec_of(self.rig.gripper).simulated:
            # The simulated gripper's stroke is known here (a real one's only once it is connected).
            g = self.sim.devices.gripper
            if self.protocol.open_width_mm > g.max_width_mm:
                raise ValueError(f"protocol.open_width_mm ({self.protocol.open_width_mm:g} mm) is wider than the "
                                 f"simulated gripper opens (sim.devices.gripper.max_width_mm = {g.max_width_mm:g} mm)")
            if self.safety.w_min_mm < g.min_width_mm:
                raise ValueError(f"safety.w_min_mm ({self.safety.w_min_mm:g} mm) is narrower than the simulated "
                                 f"gripper closes (sim.devices.gripper.min_width_mm = {g.min_width_mm:g} mm)")
        return self

    def require_settings(self, kinds: Iterable[str] | None = None) -> None:
        """Raise :class:`ConfigError` naming the first required setting of ``kinds`` that is unset.

        Called before anything connects: an unset host is a message, never a connection."""
        missing = self.rig.unset_settings(kinds)
        if missing:
            more = f" (and {', '.join(missing[1:])})" if len(missing) > 1 else ""
            raise ConfigError(f"{missing[0]} is not set in {self.source}{more}: fill it in before using this rig")

    def to_json(self) -> str:
        return self.model_dump_json()

    def to_toml(self) -> str:
        """The config as TOML; above each device's table, the drivers it could name (from the registry)."""
        notes = {f"rig.{k}": "driver: " + " | ".join(registry.drivers(k)) for k in KINDS}
        if self.protocol.grasp_width_mm is None:
            notes["protocol"] = (f"grasp_width_mm unset: the bottle's diameter + grasp_clearance_mm "
                                 f"= {self.grasp_width_mm:g} mm")
        return dump_toml(self.model_dump(mode="json"), comments=notes)


# ---------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------


def default_rig_path() -> Path:
    return Path(str(resources.files("squeezelab.data") / "rigs" / "sim.toml"))


def shipped_rig(name: str) -> Path:
    return Path(str(resources.files("squeezelab.data") / "rigs" / f"{name}.toml"))


def _read_toml(path: Path, what: str = "config file") -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read {what} ({e.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (UTF-8) file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def bottle_presets() -> list[str]:
    """The names of the shipped bottle presets (``data/bottles/NAME.toml``)."""
    d = resources.files("squeezelab.data") / "bottles"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def _is_path(preset: str) -> bool:
    return preset.endswith(".toml") or "/" in preset or "\\" in preset


def bottle_preset(preset: str, relative_to: Path | None = None) -> dict[str, Any]:
    """The ``[sim.bottle]`` table of a preset: a shipped name or a path to a TOML file
    (relative to ``relative_to``, the folder of the config that names it).

    Raises :class:`ConfigError` (one line) for an unknown name or a missing file."""
    if _is_path(preset):
        p = Path(preset).expanduser()
        if not p.is_absolute() and relative_to is not None:
            p = relative_to / p
        if not p.is_file():
            raise ConfigError(f"sim.bottle.preset: no such bottle preset file {str(p)!r} "
                              f"(shipped presets: {', '.join(bottle_presets())})")
        return _read_toml(p, "bottle preset file")
    known = bottle_presets()
    if preset not in known:
        raise ConfigError(f"sim.bottle.preset: unknown preset {preset!r} "
                          f"(known: {', '.join(known)}; or a path to a .toml file)")
    res = resources.files("squeezelab.data") / "bottles" / f"{preset}.toml"
    return tomllib.loads(res.read_text(encoding="utf-8"))


def preset_label(preset: str) -> str:
    """A preset's short name: the shipped name, or a preset file's stem (for folders and tables)."""
    return Path(preset).stem if _is_path(preset) else preset


def with_bottle_preset(cfg: "Config", preset: str) -> "Config":
    """``cfg`` with its whole ``[sim.bottle]`` replaced by a preset (a shipped name or a path to a
    TOML file); everything else is kept.  Raises :class:`ConfigError` for an unknown or bad preset."""
    data = cfg.model_dump()
    table = bottle_preset(preset)
    _check_preset(table, f"bottle preset {preset!r}")
    data["sim"]["bottle"] = {"preset": preset, **table}
    try:
        out = Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_error(e, f"bottle preset {preset!r}")) from None
    out._source = cfg.source
    return out


def _expand_preset(bottle: Any, relative_to: Path | None, source: str) -> Any:
    """A ``[sim.bottle]`` table with its preset filled in (keys given beside the preset win)."""
    if not isinstance(bottle, dict) or "preset" not in bottle:
        return bottle
    try:
        preset = bottle_preset(str(bottle["preset"]), relative_to)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None
    _check_preset(preset, f"{source}: bottle preset {bottle['preset']!r}")
    return deep_merge(preset, bottle)


def _check_preset(table: dict[str, Any], source: str) -> None:
    """A preset file's own table validated alone, so a bad key or value names the file and its key
    (``diameter_mm``), not the ``sim.bottle`` key of the config it was loaded into."""
    try:
        BottleConfig.model_validate(table)
    except ValidationError as e:
        raise ConfigError(_format_error(e, source, BottleConfig)) from None


def deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def _set_dotted(d: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    for k in keys[:-1]:
        nxt = d.setdefault(k, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {dotted}: {k!r} is not a section")
        d = nxt
    d[keys[-1]] = value


def parse_set(item: str) -> tuple[str, Any]:
    """``section.key=value`` with ``value`` a TOML literal (bare words are strings)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    key, raw = item.split("=", 1)
    key, raw = key.strip(), raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


#: Keys that moved, and where to (an old config gets told, not just "unknown key").
MOVED = {
    "agents.teleop.operator": "rig.trigger.driver ('sim-operator' for the model, 'keyboard' for you)",
    "agents.teleop.keyboard_step": "rig.trigger.step (with rig.trigger.driver = 'keyboard')",
    "agents.teleop.keyboard_big_step": "rig.trigger.big_step (with rig.trigger.driver = 'keyboard')",
}


#: pydantic's errors of a number outside its range (or not finite): told with the whole range.
_RANGE_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal", "finite_number"}


def format_validation_error(err: ValidationError, source: str, model: type | None = None,
                            prefix: str = "") -> str:
    """One line for a pydantic error of ``model`` (default :class:`Config`): ``SOURCE: KEY ...``,
    the key shown under ``prefix`` (``agents.act`` for an :class:`ACTConfig` validated alone).

    A number out of its range or not finite names the key, the value and the whole range:
    ``command line: protocol.rate_hz = 1e+09 is out of range: allowed 1 <= x <= 1000``."""
    return _format_error(err, source, model, prefix)


def _format_error(err: ValidationError, source: str, model: type | None = None, prefix: str = "") -> str:
    first = err.errors()[0]
    loc_parts = ([prefix] if prefix else []) + [str(p) for p in first["loc"]]
    allowed = range_at(model or Config, tuple(first["loc"])) if first["type"] in _RANGE_ERRORS else None
    # rig.<kind>.<driver tag>.key: the tag is pydantic's name for the union member, not a key
    if len(loc_parts) > 2 and loc_parts[0] == "rig" and loc_parts[1] in KINDS \
            and loc_parts[2] in registry.drivers(loc_parts[1]):
        del loc_parts[2]
    loc = ".".join(loc_parts)
    if first["type"] == "extra_forbidden":
        msg = f"unknown key '{loc}'" + (f": it is now {MOVED[loc]}" if loc in MOVED else "")
    elif first["type"] == "union_tag_invalid":
        ctx = first.get("ctx", {})
        msg = f"{loc}: unknown driver {ctx.get('tag')!r} (expected one of {ctx.get('expected_tags')})"
    elif allowed is not None and loc:
        got = describe_value(first.get("input"))
        what = "is not a finite number" if first["type"] == "finite_number" else "is out of range"
        msg = f"{loc} = {got} {what}: allowed {allowed}"
    elif not loc:
        msg = str(first["msg"]).removeprefix("Value error, ")
    else:
        got = first.get("input")
        shown = "" if isinstance(got, dict) else f" (got {got!r})"
        msg = f"{loc}: {str(first['msg']).removeprefix('Value error, ')}{shown}"
    more = len(err.errors()) - 1
    return f"{source}: {msg}" + (f" [and {more} more]" if more else "")


def load_config(
    path: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    sets: list[str] | None = None,
) -> Config:
    """Load the effective config: defaults <- TOML file <- overrides <- ``--set`` items.

    A bottle preset (``sim.bottle.preset``: a shipped name or a path to a TOML
    file) supplies the whole ``[sim.bottle]`` table; keys written beside it win.
    A preset named on the command line replaces the file's bottle, then the
    command line's other ``sim.bottle`` keys apply."""
    p = Path(path) if path is not None else default_rig_path()
    data = _read_toml(p)
    source = str(p)
    if isinstance(data.get("sim"), dict) and "bottle" in data["sim"]:
        data["sim"]["bottle"] = _expand_preset(data["sim"]["bottle"], p.parent, source)
    try:
        cfg = Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_error(e, source)) from None
    extra: dict[str, Any] = {}
    for dotted, value in (overrides or {}).items():
        if value is not None:
            _set_dotted(extra, dotted, value)
    for item in sets or []:
        k, v = parse_set(item)
        _set_dotted(extra, k, v)
    if extra:
        base = cfg.model_dump()
        # Switching a device to another driver replaces its whole section
        # (the settings of one driver mean nothing to another).
        for kind, sec in extra.get("rig", {}).items():
            if isinstance(sec, dict) and "driver" in sec and isinstance(base["rig"].get(kind), dict) \
                    and base["rig"][kind].get("driver") != sec["driver"]:
                base["rig"][kind] = {}
        # Likewise a new bottle preset replaces the whole bottle.
        bottle = extra.get("sim", {}).get("bottle") if isinstance(extra.get("sim"), dict) else None
        if isinstance(bottle, dict) and "preset" in bottle:
            extra["sim"]["bottle"] = _expand_preset(bottle, None, "command line")
            base["sim"]["bottle"] = {}
        merged = deep_merge(base, extra)
        try:
            cfg = Config.model_validate(merged)
        except ValidationError as e:
            raise ConfigError(_format_error(e, "command line")) from None
    try:
        cfg.rig.realtime  # noqa: B018 - validates the clock choice
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None
    cfg._source = source
    return cfg


def config_from_json(text: str) -> Config:
    """Rebuild a config saved in an episode or checkpoint (plain JSON, never a pickle)."""
    data = json.loads(text)
    return Config.model_validate(data)
