"""Configuration: pydantic models for the rig, the simulator, the protocol and the agents.

Layers, later wins:

1. the defaults written in these models -- they *are* the simulated rig, so
   every command runs out of the box;
2. one TOML file (``--config FILE``; without it the shipped
   ``data/rigs/sim.toml``);
3. command-line flags (``--seed``, ``--realtime``, ``--set section.key=value``, ...).

An unknown key or a bad value is a :class:`ConfigError` whose message is one
line naming the key and the file; the CLI prints it and exits with code 2.

Configs are plain data: TOML in, JSON/TOML out.  Nothing here ever unpickles.
"""

from __future__ import annotations

import json
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, ClassVar, Iterable, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator


class ConfigError(ValueError):
    """A config problem, already phrased as one line for the operator."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)

    #: Settings a real device cannot be reached without.  They default to None ("not set"):
    #: a shipped config never names an address that might belong to somebody else's machine.
    REQUIRED: ClassVar[tuple[str, ...]] = ()

    def unset(self) -> list[str]:
        """The names in :attr:`REQUIRED` that this section leaves unset."""
        return [k for k in self.REQUIRED if getattr(self, k) in (None, "")]


PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


# ---------------------------------------------------------------------------
# Rig: which driver serves each device, and its settings
# ---------------------------------------------------------------------------


class SimPressureCfg(Strict):
    driver: Literal["sim"] = "sim"
    stale_after_s: PositiveFloat = 0.25


class BlePressureCfg(Strict):
    """The instrumented bottle's nRF52840, streaming over BLE (bleak)."""

    driver: Literal["ble"] = "ble"
    address: str | None = Field(None, description="MAC address (Linux) or UUID (macOS)")
    name: str | None = Field(None, description="advertised name, used when no address is given")
    char_uuid: str = "0000c138-0000-1000-8000-00805f9b34fb"
    payload_format: str = Field("<ff", description="struct format: pressure, temperature")
    pressure_scale: PositiveFloat = Field(100.0, description="payload unit to Pa (mbar -> Pa = 100)")
    scan_timeout_s: PositiveFloat = 10.0
    connect_timeout_s: PositiveFloat = 20.0
    reconnect_min_s: PositiveFloat = 0.5
    reconnect_max_s: PositiveFloat = 10.0
    first_sample_timeout_s: PositiveFloat = Field(5.0, description="connected, but no notification: give up")
    silent_reconnect_s: PositiveFloat = Field(3.0, description="no notification for this long: reconnect")
    plausible_pa: tuple[float, float] = Field(
        (1_000.0, 1_500_000.0), description="readings outside [low, high] Pa are dropped (MS5803-14BA: 0-14 bar)")
    stale_after_s: PositiveFloat = 0.25

    @field_validator("payload_format")
    @classmethod
    def _payload_format(cls, v: str) -> str:
        import struct

        try:
            n = len(struct.unpack(v, bytes(struct.calcsize(v))))
        except struct.error as e:
            raise ValueError(f"not a struct format ({e})") from None
        if n not in (1, 2) or any(c in v for c in "sSpP?xc"):
            raise ValueError("payload_format must unpack to 1 or 2 numbers: pressure[, temperature]")
        return v

    @model_validator(mode="after")
    def _address_or_name(self) -> "BlePressureCfg":
        if not self.address and not self.name:
            raise ValueError("give the bottle's BLE 'address' or its advertised 'name'")
        lo, hi = self.plausible_pa
        if not lo < hi:
            raise ValueError("plausible_pa must be [low, high] with low < high")
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError("reconnect_min_s must not exceed reconnect_max_s")
        return self


class SimScaleCfg(Strict):
    driver: Literal["sim"] = "sim"
    stale_after_s: PositiveFloat = 1.5


class KernScaleCfg(Strict):
    """Kern PCB over RS-232 (pyserial)."""

    driver: Literal["kern"] = "kern"
    port: str = "/dev/ttyUSB1"
    baud: Literal[1200, 2400, 4800, 9600, 19200] = 9600
    mode: Literal["continuous", "polled"] = Field(
        "continuous", description="continuous: scale menu AU PC (it streams); polled: send 'w' at poll_hz")
    poll_hz: Annotated[float, Field(gt=0, le=20)] = 4.0
    answer_timeout_s: PositiveFloat = Field(3.0, description="connect: wait this long for a first reading")
    tare_timeout_s: PositiveFloat = Field(5.0, description="tare: wait this long for a reading after 't'")
    stale_after_s: PositiveFloat = 1.5


class SimTactileCfg(Strict):
    driver: Literal["sim"] = "sim"
    stale_after_s: PositiveFloat = 0.25


class MagTouchCfg(Strict):
    """The magnetic 2x2 fingertip, read by an Arduino over USB serial."""

    driver: Literal["magtouch"] = "magtouch"
    port: str = "/dev/ttyACM0"
    baud: int = 115200
    calibration: str | None = Field(None, description="npz/json calibration file (never a pickle); required")
    baseline_samples: int = Field(100, ge=1, description="untouched frames averaged at start as the zero field")
    baseline_timeout_s: PositiveFloat = Field(10.0, description="connect: wait this long for the baseline")
    lsb_xy_ut: PositiveFloat = Field(0.150, description="MLX90393 x/y sensitivity (GAIN 7, RES 0), uT/LSB")
    lsb_z_ut: PositiveFloat = Field(0.242, description="MLX90393 z sensitivity (GAIN 7, RES 0), uT/LSB")
    taxel_order: list[int] = Field([3, 2, 0, 1], description="published taxel i = PCB taxel taxel_order[i]")
    stale_after_s: PositiveFloat = 0.25

    @field_validator("taxel_order")
    @classmethod
    def _permutation(cls, v: list[int]) -> list[int]:
        if sorted(v) != [0, 1, 2, 3]:
            raise ValueError("taxel_order must be a permutation of [0, 1, 2, 3]")
        return v


class SimCameraCfg(Strict):
    driver: Literal["sim"] = "sim"
    height: int = Field(72, ge=16, le=1080)
    width: int = Field(96, ge=16, le=1920)
    fps: PositiveFloat = 30.0
    stale_after_s: PositiveFloat = 0.25


class RealSenseCfg(Strict):
    """Intel RealSense D435 wrist camera (pyrealsense2): a native colour mode,
    centre-cropped to the policy's aspect ratio and resized to (height, width)."""

    driver: Literal["realsense"] = "realsense"
    serial: str | None = Field(None, description="pick one camera by serial number (default: the first found)")
    capture_width: int = Field(640, ge=16, description="a native colour mode, e.g. 640x480, 848x480, 1280x720")
    capture_height: int = Field(480, ge=16)
    fps: int = Field(30, ge=1, le=90)
    format: Literal["rgb8", "bgr8"] = Field("rgb8", description="native pixel format asked of the camera; frames are RGB either way")
    height: int = Field(72, ge=16, le=1080)
    width: int = Field(96, ge=16, le=1920)
    frame_timeout_s: PositiveFloat = Field(1.0, description="one wait of the reader thread for a frame")
    connect_timeout_s: PositiveFloat = 10.0
    playback_file: str | None = Field(None, description="replay a recording (.db3 or .bag) instead of a live camera")
    playback_realtime: bool = Field(True, description="replay at the recorded pace (false: as fast as read)")
    stale_after_s: PositiveFloat = 0.25


class NoCameraCfg(Strict):
    """No camera: episodes carry no images (faster simulation, scoring-only datasets)."""

    driver: Literal["none"] = "none"


class SimGripperCfg(Strict):
    driver: Literal["sim"] = "sim"
    stale_after_s: PositiveFloat = 0.25


class SchunkCfg(Strict):
    """Schunk EGK 40 over Modbus RTU (pymodbus).

    ``port`` is a serial device or any pyserial URL, e.g. ``socket://HOST:PORT``
    for an RS-485-to-Ethernet gateway (or the UR e-Series tool RS-485 URCap)."""

    driver: Literal["schunk"] = "schunk"
    port: str = "/dev/ttyUSB0"
    baud: int = 115200
    parity: Literal["N", "E", "O"] = Field("E", description="bkstools: 8E1; some SCHUNK firmware/ROS setups use N")
    stopbits: Literal[1, 2] = 1
    slave: int = Field(12, ge=1, le=247)
    timeout_s: PositiveFloat = Field(0.05, description="answer timeout of one Modbus request")
    retries: int = Field(1, ge=0, le=5, description="repeats of a request that got no (valid) answer")
    keepalive_s: float = Field(
        0.04, gt=0, le=0.05, description="poll period of actual_pos; the module drops communication after ~50 ms of silence"
    )
    connect_timeout_s: PositiveFloat = 3.0
    max_reacks: int = Field(
        3, ge=0, description="automatic re-ACKs of a blocked/aborted move within reack_window_s before a fault"
    )
    reack_window_s: PositiveFloat = 2.0
    stale_after_s: PositiveFloat = 0.25


class SimArmCfg(Strict):
    driver: Literal["sim"] = "sim"


class UR3Cfg(Strict):
    """UR3 over ur-rtde, run in a child process."""

    driver: Literal["ur3"] = "ur3"
    REQUIRED: ClassVar[tuple[str, ...]] = ("host",)
    host: str | None = Field(None, description="the UR3's IP address (required; no default on purpose)")
    speed: PositiveFloat = Field(0.25, description="moveL tool speed, m/s")
    acceleration: PositiveFloat = Field(1.2, description="moveL tool acceleration, m/s^2")
    joint_speed: PositiveFloat = Field(1.05, description="moveJ speed of the leading joint, rad/s")
    joint_acceleration: PositiveFloat = Field(1.4, description="moveJ acceleration, rad/s^2")
    stop_acceleration: PositiveFloat = Field(10.0, description="stopL/stopJ deceleration")
    call_timeout_s: PositiveFloat = Field(30.0, description="the longest one whole move may take")
    command_timeout_s: PositiveFloat = Field(5.0, description="the longest one ur_rtde call may block the arm process")
    connect_timeout_s: PositiveFloat = Field(20.0, description="start of the arm process and the ur_rtde handshake")
    heartbeat_timeout_s: PositiveFloat = Field(3.0, description="silence of an idle arm process before it counts as hung")
    state_hz: PositiveFloat = Field(20.0, description="rate of state reports from the arm process")
    position_tolerance_m: PositiveFloat = 0.002
    rotation_tolerance_rad: PositiveFloat = 0.02
    joint_tolerance_rad: PositiveFloat = 0.01
    joint_poses: dict[str, list[float]] = Field(
        default_factory=dict,
        description="joint targets (rad) for poses reached with moveJ; the other poses use moveL to the TCP pose",
    )
    poses: dict[str, list[float]] = Field(
        default_factory=lambda: {
            "holder": [0.30, -0.20, 0.25, 0.0, 3.1416, 0.0],
            "grasp": [0.30, -0.20, 0.12, 0.0, 3.1416, 0.0],
            "above_scale": [0.30, 0.10, 0.35, 0.0, 3.1416, 0.0],
            "inverted": [0.30, 0.10, 0.35, 3.1416, 0.0, 0.0],
            "upright": [0.30, 0.10, 0.35, 0.0, 3.1416, 0.0],
        },
        description="TCP poses [x, y, z, rx, ry, rz] (m, rotation vector)",
    )

    @field_validator("poses")
    @classmethod
    def _six(cls, v: dict[str, list[float]]) -> dict[str, list[float]]:
        for name, pose in v.items():
            if len(pose) != 6 or not all(math.isfinite(x) for x in pose):
                raise ValueError(f"pose {name!r} must be 6 finite numbers [x, y, z, rx, ry, rz]")
        return v

    @field_validator("joint_poses")
    @classmethod
    def _six_joints(cls, v: dict[str, list[float]]) -> dict[str, list[float]]:
        for name, q in v.items():
            if len(q) != 6 or not all(math.isfinite(x) for x in q):
                raise ValueError(f"joint pose {name!r} must be 6 finite joint angles (rad)")
        return v


class SimTriggerCfg(Strict):
    driver: Literal["sim"] = "sim"


class NoTriggerCfg(Strict):
    driver: Literal["none"] = "none"


class GelloTriggerCfg(Strict):
    """The Gello arm's trigger: one Dynamixel servo, protocol 2.0."""

    driver: Literal["gello"] = "gello"
    port: str = "/dev/ttyUSB2"
    baud: Literal[9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000] = 57600
    servo_id: int = Field(7, ge=0, le=252)
    open_deg: float = Field(20.0, allow_inf_nan=False, description="Present Position (deg) with the trigger released")
    closed_deg: float = Field(-22.0, allow_inf_nan=False, description="Present Position (deg) fully squeezed")
    poll_hz: PositiveFloat = Field(200.0, description="Present Position reads per second (reader thread)")
    retry_backoff_s: PositiveFloat = Field(0.1, description="pause after a failed read before the next try")
    stale_after_s: PositiveFloat = 0.25

    @model_validator(mode="after")
    def _distinct_angles(self) -> "GelloTriggerCfg":
        if abs(self.closed_deg - self.open_deg) < 1.0:
            raise ValueError("open_deg and closed_deg must differ by at least 1 degree (run `squeezelab calibrate-trigger`)")
        return self


def _union(*types: type) -> Any:
    return Annotated[Union[types], Field(discriminator="driver")]  # type: ignore[valid-type]


class RigConfig(Strict):
    name: str = "sim"
    clock: Literal["auto", "virtual", "realtime"] = Field(
        "auto", description="auto: virtual when every device is simulated, else real time"
    )
    pressure: _union(SimPressureCfg, BlePressureCfg) = SimPressureCfg()
    scale: _union(SimScaleCfg, KernScaleCfg) = SimScaleCfg()
    tactile: _union(SimTactileCfg, MagTouchCfg) = SimTactileCfg()
    camera: _union(SimCameraCfg, RealSenseCfg, NoCameraCfg) = SimCameraCfg()
    gripper: _union(SimGripperCfg, SchunkCfg) = SimGripperCfg()
    arm: _union(SimArmCfg, UR3Cfg) = SimArmCfg()
    trigger: _union(SimTriggerCfg, GelloTriggerCfg, NoTriggerCfg) = SimTriggerCfg()
    refill: Literal["auto", "prompt"] = Field(
        "auto", description="auto: the simulator refills the bottle; prompt: ask the operator"
    )
    rt_priority: int = Field(
        0, ge=0, le=99,
        description="SCHED_FIFO priority of the control thread on the real-time clock (0: normal; needs root or CAP_SYS_NICE)",
    )

    DEVICE_FIELDS: ClassVar[tuple[str, ...]] = ("pressure", "scale", "tactile", "camera", "gripper", "arm", "trigger")

    def drivers(self) -> dict[str, str]:
        return {k: getattr(self, k).driver for k in self.DEVICE_FIELDS}

    def unset_settings(self, kinds: "Iterable[str] | None" = None) -> list[str]:
        """Dotted names (``rig.arm.host``) of required settings left unset, for ``kinds`` (default: all)."""
        out = []
        for k in (self.DEVICE_FIELDS if kinds is None else kinds):
            out += [f"rig.{k}.{name}" for name in getattr(self, k).unset()]
        return out

    @property
    def all_sim(self) -> bool:
        return all(d in ("sim", "none") for d in self.drivers().values())

    @property
    def realtime(self) -> bool:
        if self.clock == "auto":
            return not self.all_sim
        if self.clock == "virtual" and not self.all_sim:
            raise ConfigError(
                "rig.clock = 'virtual' needs every device simulated; real drivers: "
                + ", ".join(k for k, d in self.drivers().items() if d not in ("sim", "none"))
            )
        return self.clock == "realtime"


# ---------------------------------------------------------------------------
# Simulator: the bottle, the liquid, the devices
# ---------------------------------------------------------------------------


class LiquidCfg(Strict):
    """A yield-stress, shear-thinning liquid (Herschel-Bulkley)."""

    name: str = "water + 2 wt% xanthan gum"
    density_g_ml: PositiveFloat = 1.0
    yield_stress_pa: NonNegFloat = 20.0
    consistency_pa_sn: PositiveFloat = 3.65       # K in tau = tau_y + K * rate^n
    flow_index: Annotated[float, Field(gt=0, le=1)] = 0.5
    surface_tension_n_m: NonNegFloat = 0.07


class OrificeCfg(Strict):
    """The bottle's opening: a short nozzle with no valve."""

    diameter_mm: PositiveFloat = 2.4
    length_mm: PositiveFloat = 6.0
    discharge_coeff: Fraction = 0.8


class DisturbanceCfg(Strict):
    resistance_sigma: NonNegFloat = Field(0.03, description="log-sd of the flow-resistance fluctuation")
    resistance_tau_s: PositiveFloat = 1.0
    bubble_rate_hz: NonNegFloat = Field(0.08, description="air pockets passing the opening")
    bubble_duration_s: PositiveFloat = 0.2
    bubble_gain: PositiveFloat = Field(4.0, description="conductance multiplier while a bubble passes")
    air_ingress_pa: PositiveFloat = Field(250.0, description="under-pressure at which air is sucked in")
    atmosphere_drift_pa: NonNegFloat = Field(30.0, description="slow weather drift of atmospheric pressure")


class BottleCfg(Strict):
    """One squeeze bottle and its filling.  A preset names a complete set."""

    preset: str = "condiment-xanthan"
    diameter_mm: PositiveFloat = 64.0
    volume_ml: PositiveFloat = 350.0
    squeeze_length_mm: PositiveFloat = Field(55.0, description="effective length of wall the fingers deform")
    squeeze_exponent: Annotated[float, Field(ge=1, le=3)] = Field(1.3, description="p in V_sq ~ (d + d0)^p")
    squeeze_offset_mm: NonNegFloat = Field(0.5, description="d0: the wall's initial give")
    wall_compliance_ml_kpa: NonNegFloat = Field(2.0, description="volume the walls give per kPa inside")
    wall_stiffness_n_mm: PositiveFloat = Field(0.35, description="contact force per mm of squeeze (walls)")
    fill_g: PositiveFloat = 262.0
    fill_jitter_g: NonNegFloat = 6.0
    residual_g: NonNegFloat = Field(10.0, description="liquid that clings to the walls and never leaves")
    empty_mass_g: PositiveFloat = 38.0
    settle_tau_s: PositiveFloat = Field(0.9, description="liquid running down to the cap after inversion")
    equalise_tau_s: PositiveFloat = Field(0.15, description="air exchange through the opening when upright")
    drop_height_m: PositiveFloat = Field(0.18, description="opening above the scale pan")
    liquid: LiquidCfg = LiquidCfg()
    orifice: OrificeCfg = OrificeCfg()
    disturbances: DisturbanceCfg = DisturbanceCfg()


class SimPressureDevCfg(Strict):
    """MS5803-14BA behind an nRF52840 BLE link."""

    rate_hz: PositiveFloat = 50.0
    rate_jitter: Fraction = 0.05
    latency_s: NonNegFloat = 0.015
    latency_jitter_s: NonNegFloat = 0.005
    noise_pa: NonNegFloat = Field(20.0, description="MS5803-14BA at OSR 4096: 0.2 mbar RMS")
    quantum_pa: NonNegFloat = Field(10.0, description="0.1 mbar output resolution")
    drop_prob: Fraction = 0.005
    offset_pa: float = Field(0.0, description="sensor offset (cancels in P - P_rest)")


class SimScaleDevCfg(Strict):
    rate_min_hz: PositiveFloat = 3.0
    rate_max_hz: PositiveFloat = 4.0
    quantum_g: PositiveFloat = 0.1
    settle_tau_s: PositiveFloat = 0.25
    noise_g: NonNegFloat = 0.02
    latency_s: NonNegFloat = 0.02
    unstable_rate_g_s: PositiveFloat = Field(0.3, description="weight change above which readings are unstable")


class SimGripperDevCfg(Strict):
    resolution_mm: PositiveFloat = 0.01
    max_speed_mm_s: PositiveFloat = 55.0
    latency_s: NonNegFloat = 0.012
    tau_s: PositiveFloat = Field(0.03, description="position loop lag")
    min_width_mm: NonNegFloat = 0.0
    max_width_mm: PositiveFloat = 82.9
    rate_hz: PositiveFloat = 20.0


class SimTactileDevCfg(Strict):
    rate_hz: PositiveFloat = 30.0
    noise_n: NonNegFloat = 0.015
    drift_n_sqrt_s: NonNegFloat = 0.003
    pad_area_mm2: PositiveFloat = 144.0
    latency_s: NonNegFloat = 0.01


class SimArmDevCfg(Strict):
    grasp_s: PositiveFloat = 3.0
    lift_s: PositiveFloat = 2.0
    turn_s: PositiveFloat = 2.0
    place_s: PositiveFloat = 3.0
    jitter: Fraction = 0.05


class SimCameraDevCfg(Strict):
    latency_s: NonNegFloat = 0.03
    noise: NonNegFloat = Field(3.0, description="pixel noise, 8-bit levels")
    brightness_jitter: Fraction = 0.06


class SimDevicesCfg(Strict):
    pressure: SimPressureDevCfg = SimPressureDevCfg()
    scale: SimScaleDevCfg = SimScaleDevCfg()
    gripper: SimGripperDevCfg = SimGripperDevCfg()
    tactile: SimTactileDevCfg = SimTactileDevCfg()
    arm: SimArmDevCfg = SimArmDevCfg()
    camera: SimCameraDevCfg = SimCameraDevCfg()


Span = tuple[float, float]


class OperatorModelCfg(Strict):
    """The simulated teleoperator on the Gello trigger (squeezelab.sim.operator), calibrated
    to the paper's Teleop set (sigma 126 +- 58 Pa over 42 trials, 40 % below 105 Pa).

    Trigger positions and speeds are in trigger units (0 released .. 1 fully squeezed)."""

    target_flow_g_s: PositiveFloat = Field(1.0, description="the lowest constant stream the operator aims for (g/s)")
    target_sd: NonNegFloat = Field(0.12, description="log-sd of that aim from trial to trial")
    break_flow_g_s: PositiveFloat = Field(0.45, description="below this flow the stream breaks into drops")
    delay_s: NonNegFloat = Field(0.25, description="perception delay: the stream judged is this old (s)")
    delay_jitter_s: NonNegFloat = Field(0.05, description="sd of that delay from one judgement to the next (s)")
    judge_sd: NonNegFloat = Field(0.12, description="log-sd of the multiplicative noise on the judged flow")
    interval_s: Span = Field((0.3, 1.0), description="time between two corrections, uniform in [low, high] (s)")
    gain_per_g_s: NonNegFloat = Field(0.015, description="size of a correction per g/s of judged error")
    gain_sd: NonNegFloat = Field(0.3, description="log-sd of one correction's size around gain x error")
    attention_sd: NonNegFloat = Field(0.4, description="log-sd of the operator's gain from trial to trial")
    deadband_g_s: NonNegFloat = Field(0.05, description="judged errors smaller than this are left alone (g/s)")
    max_correction: PositiveFloat = Field(0.03, description="the largest single correction of the finger")
    rate_prior_per_s: NonNegFloat = Field(0.012, description="steady squeeze speed the operator starts a trial with (1/s)")
    rate_gain: NonNegFloat = Field(0.004, description="change of that steady speed per g/s of judged error, per correction (1/s)")
    rate_max_per_s: PositiveFloat = Field(0.1, description="the steady squeeze speed never exceeds this (1/s)")
    finger_hz: PositiveFloat = Field(3.0, description="natural frequency of the finger on the trigger (Hz)")
    finger_damping: PositiveFloat = Field(0.55, description="damping ratio of the finger: below 1, every correction overshoots")
    tremor: NonNegFloat = Field(0.0008, description="amplitude of the physiological tremor")
    tremor_hz: PositiveFloat = Field(9.0, description="frequency of the tremor (Hz)")
    drift_sd: NonNegFloat = Field(0.002, description="sd of the slow wander of the finger")
    drift_tau_s: PositiveFloat = Field(2.0, description="time constant of that wander (s)")
    start_after_s: NonNegFloat = Field(
        4.0, description="starts this long after the bottle hangs inverted (the protocol settles 3 s, reads P_rest 0.5 s)")
    start_jitter_s: NonNegFloat = Field(0.3, description="sd of that start (s)")
    first_start: Literal["zero", "high"] = Field("zero", description="how the first trial of a run starts; then they alternate")
    search_rate_per_s: PositiveFloat = Field(0.04, description="from zero flow: squeeze at this speed until a stream shows (1/s)")
    high_factor: PositiveFloat = Field(1.6, description="from high: squeeze quickly to this multiple of the aimed flow ...")
    high_rate_per_s: PositiveFloat = Field(0.2, description="... at this trigger speed (1/s) ...")
    high_hold_s: NonNegFloat = Field(0.4, description="... and hold it this long before backing off (s)")
    min_trial_s: NonNegFloat = Field(
        2.0, description="a squeeze shorter than this (the bottle turned back at once: empty) is not a trial")

    @field_validator("interval_s")
    @classmethod
    def _interval(cls, v: Span) -> Span:
        if not 0 < v[0] <= v[1]:
            raise ValueError("interval_s must be [low, high] with 0 < low <= high")
        return v


class HandModelCfg(Strict):
    """The simulated people of the manual trials (squeezelab.sim.hand), calibrated to the
    paper's manual set (34 trials from 5 people; best sigma 105 Pa, some above 1000 Pa).

    A pair ``(best, worst)`` is the value for the most and the least skilled person;
    each person's skill (0 worst .. 1 best; successive people follow a golden-ratio
    sequence from a seeded start) interpolates between the two.
    Volumes are the hand's squeeze of the bottle (mL)."""

    rate_hz: PositiveFloat = Field(100.0, description="how often the hand is updated (Hz)")
    turn_s: PositiveFloat = Field(1.0, description="a person turns the bottle over in this long (s)")
    skill_jitter: NonNegFloat = Field(0.05, description="random part of each person's skill (0 worst .. 1 best)")
    reaction_s: Span = Field((0.2, 0.5), description="from the start prompt to the first squeeze (s), best .. worst")
    target_flow_g_s: Span = Field((2.5, 6.0), description="the flow a person aims for (g/s), best .. worst (the skilled aim lower)")
    target_person_sd: NonNegFloat = Field(0.15, description="log-sd of that aim from person to person")
    target_sd: NonNegFloat = Field(0.15, description="log-sd of a person's aim from trial to trial")
    delay_s: Span = Field((0.25, 0.45), description="perception delay (s), best .. worst")
    judge_sd: Span = Field((0.11, 0.25), description="log-sd of the noise on the judged flow, best .. worst")
    interval_s: Span = Field((0.5, 1.5), description="time between corrections of the best person, uniform in [low, high] (s)")
    slowness: Span = Field((1.0, 1.8), description="factor on those intervals, best .. worst (a hand needs more force)")
    gain_ml_per_g_s: Span = Field((1.0, 2.6), description="squeeze change per g/s of judged error (mL), best .. worst")
    gain_sd: NonNegFloat = Field(0.35, description="log-sd of one correction's size")
    min_step_ml: Span = Field((0.3, 1.2), description="the smallest correction a hand makes (mL), best .. worst")
    rate_gain: NonNegFloat = Field(0.15, description="change of the steady squeeze rate per g/s of error, per correction (mL/s)")
    rate_prior: Span = Field((0.8, 0.5), description="steady squeeze rate at the start, as a share of the aimed flow, best .. worst")
    hand_tau_s: Span = Field((0.12, 0.25), description="lag of the hand behind the intended squeeze (s), best .. worst")
    max_speed_ml_s: Span = Field((25.0, 12.0), description="fastest squeeze or correction (mL/s), best .. worst")
    release_tau_s: PositiveFloat = Field(0.1, description="letting go: the hand opens (and the walls spring back) this fast (s)")
    tremor_ml: Span = Field((0.1, 0.35), description="amplitude of the tremor (mL), best .. worst")
    tremor_hz: PositiveFloat = Field(8.0, description="frequency of the tremor (Hz)")
    drift_ml: Span = Field((0.08, 0.5), description="sd of the slow wander of the grip (mL), best .. worst")
    drift_tau_s: PositiveFloat = Field(1.5, description="time constant of that wander (s)")
    search_ml_s: PositiveFloat = Field(10.0, description="from zero flow: squeeze at this rate until a stream shows (mL/s)")
    break_flow_g_s: PositiveFloat = Field(0.45, description="below this flow the stream breaks into drops (g/s)")
    max_squeeze_ml: PositiveFloat = Field(150.0, description="the most a hand can squeeze out of the bottle's volume (mL)")
    strategy_best: tuple[float, float, float, float] = Field(
        (0.8, 0.0, 0.1, 0.1), description="chances of steady, pulsing, ramp, over-squeeze-then-relax for the best person")
    strategy_worst: tuple[float, float, float, float] = Field(
        (0.25, 0.3, 0.25, 0.2), description="the same for the least skilled person")
    pulse_hz: Span = Field((0.6, 1.5), description="pumping frequency of the pulsing strategy, uniform (Hz)")
    pulse_ml: Span = Field((1.5, 8.0), description="pumping depth, uniform (mL)")
    ramp_error: Span = Field((0.6, 1.6), description="ramp strategy: the steady rate guessed, as a share of the aimed flow")
    ramp_interval_s: Span = Field((2.5, 4.0), description="ramp strategy: the rare corrections come this far apart (s)")
    over_factor: PositiveFloat = Field(1.8, description="over-squeeze: first squeeze to this multiple of the aimed flow ...")
    over_hold_s: NonNegFloat = Field(0.5, description="... hold it this long, then relax into steady squeezing (s)")
    fatigue_trial: NonNegFloat = Field(0.5, description="tremor and wander grow by this share over a 10 s trial")
    fatigue_bottle: NonNegFloat = Field(0.08, description="tremor, wander and slowness grow by this share per trial of the bottle")
    sag_ml_s: NonNegFloat = Field(0.3, description="a tired grip relaxes at up to this rate, for the person to correct (mL/s)")

    @model_validator(mode="after")
    def _check(self) -> "HandModelCfg":
        for name in ("strategy_best", "strategy_worst"):
            w = getattr(self, name)
            if any(x < 0 for x in w) or sum(w) <= 0:
                raise ValueError(f"{name} must be 4 chances >= 0 with a positive sum")
        for name in ("interval_s", "pulse_hz", "pulse_ml", "ramp_error", "ramp_interval_s"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be [low, high] with 0 < low <= high")
        return self


class SimConfig(Strict):
    atmosphere_pa: PositiveFloat = 101325.0
    dt_max_s: Annotated[float, Field(gt=0, le=0.05)] = 0.02
    bottle: BottleCfg = BottleCfg()
    devices: SimDevicesCfg = SimDevicesCfg()
    operator: OperatorModelCfg = OperatorModelCfg()
    hand: HandModelCfg = HandModelCfg()


# ---------------------------------------------------------------------------
# Protocol, safety, agents, episodes
# ---------------------------------------------------------------------------


class ProtocolCfg(Strict):
    rate_hz: PositiveFloat = 15.0
    squeeze_speed_mm_s: PositiveFloat = 5.0
    s_max_g: PositiveFloat = 25.0
    max_duration_s: PositiveFloat = 60.0
    p_init: Literal["random", "rest"] = Field(
        "random", description="random: uniform in p_init_window_pa around P_rest; rest: start from P_rest"
    )
    p_init_window_pa: tuple[float, float] = (-2500.0, 2500.0)
    grasp_width_mm: PositiveFloat = Field(64.5, description="loose grasp of the bottle")
    open_width_mm: PositiveFloat = Field(80.0, description="open, to take or leave the bottle")
    settle_s: NonNegFloat = Field(3.0, description="wait after inverting before reading P_rest")
    average_s: PositiveFloat = Field(0.5, description="averaging window for P_rest and P_upright")
    equalise_s: NonNegFloat = Field(1.5, description="upright wait for the air to equalise")
    empty_threshold_pa: PositiveFloat = Field(100.0, description="inverted - upright below this: empty")
    record_squeeze: bool = Field(True, description="record the squeeze to P_init (negative /time)")
    fault_wait_s: PositiveFloat = Field(600.0, description="after a fault, wait this long for the sensors, then end the run")

    @field_validator("p_init_window_pa")
    @classmethod
    def _window(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not v[0] <= v[1]:
            raise ValueError("p_init_window_pa must be [low, high] with low <= high")
        return v


class SafetyCfg(Strict):
    """Limits that hold whatever the agent says (enforced in the gripper layer)."""

    w_min_mm: PositiveFloat = Field(20.0, description="minimum opening W_min; also a stop condition")
    max_step_mm: PositiveFloat = Field(0.6, description="largest move per control cycle")
    max_speed_mm_s: PositiveFloat = 20.0


class PIConfig(Strict):
    """u[k] = Kp e[k] + I[k],  I[k] = alpha I[k-1] + Ki Ts e[k],  e = P - setpoint (Pa),
    u = change of opening (mm): positive opens."""

    kp_mm_pa: float = 4.0e-4
    ki_mm_pa_s: float = 2.0e-3
    alpha: Fraction = 0.95
    setpoint_offset_pa: float = 1200.0


class ConstantConfig(Strict):
    speed_mm_s: float = Field(0.6, description="closing speed, mm/s")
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
    chunk_size: int = Field(10, ge=1, le=1000, description="actions predicted per forward pass")
    image_size: tuple[int, int] | None = Field(
        None, description="model input [height, width]; None: the camera's own size (no resizing)")
    # architecture
    dim_model: int = Field(512, ge=8)
    n_heads: int = Field(8, ge=1)
    dim_feedforward: int = Field(3200, ge=1)
    n_encoder_layers: int = Field(4, ge=1)
    n_decoder_layers: int = Field(1, ge=1, description="1 as LeRobot: the original's 7 were never used (act#25)")
    n_vae_encoder_layers: int = Field(4, ge=1)
    latent_dim: int = Field(32, ge=1)
    use_vae: bool = True
    dropout: Fraction = 0.1
    pre_norm: bool = False
    # loss and optimiser
    kl_weight: NonNegFloat = 10.0
    lr: PositiveFloat = 1e-5
    lr_backbone: NonNegFloat = Field(1e-5, description="0 freezes the backbone")
    weight_decay: NonNegFloat = 1e-4
    grad_clip_norm: NonNegFloat = Field(10.0, description="max gradient norm; 0 = no clipping")
    # training schedule
    steps: int = Field(2500, ge=1, description="optimiser steps (sized for ~32 min on 2 CPU cores at 72x96)")
    batch_size: int = Field(8, ge=1)
    val_fraction: Fraction = Field(0.2, description="share of trials held out for validation")
    val_every: int = Field(250, ge=1, description="steps between validations (and best.pt)")
    val_batches: int = Field(8, ge=1, description="batches per validation (fixed samples)")
    save_every: int = Field(500, ge=1, description="steps between last.pt saves")
    seed: int = 0
    std_floor: PositiveFloat = Field(1e-2, description="lower bound of the normalisation std (as ACT)")
    precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto", description="auto: bf16 autocast where the hardware has native bf16, else fp32")
    calibrate_backbone: bool = Field(
        True, description="without pretrained weights: set the frozen batch norms from training images")
    cache_images_mb: NonNegFloat = Field(
        4096.0, description="hold the training images in memory up to this size, else read per sample")
    # inference
    temporal_ensemble_coeff: float | None = Field(
        None, description="None: first action of each chunk (the paper); else exp(-coeff*i) ensembling")
    threads: int | None = Field(None, ge=1, description="inference threads (torch or OpenVINO); None: all cores")
    compile: bool = Field(False, description="torch.compile the inference model (falls back if it fails)")
    runtime: Literal["auto", "torch", "openvino"] = Field(
        "auto", description="auto: OpenVINO on a CPU when the [openvino] extra is installed, else torch; "
                            "CUDA always runs torch")
    inference_precision: Literal["auto", "fp32", "bf16", "int8"] = Field(
        "auto", description="auto: int8 on OpenVINO (checked against fp32 on held-out frames, bf16/fp32 if it "
                            "misses), `precision`'s rule on torch; int8 needs OpenVINO")

    @model_validator(mode="after")
    def _shapes(self) -> "ACTConfig":
        if self.dim_model % self.n_heads:
            raise ValueError(f"dim_model {self.dim_model} must be a multiple of n_heads {self.n_heads}")
        if self.dim_model % 4:
            raise ValueError("dim_model must be a multiple of 4 (2-D sine position embedding)")
        if self.image_size is not None and not all(16 <= v <= 4096 for v in self.image_size):
            raise ValueError("image_size must be [height, width], each 16..4096 pixels")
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
    grasp (protocol.grasp_width_mm), fully squeezed (1) = W_min (safety.w_min_mm)."""

    p_init: Literal["random", "rest"] = Field(
        "rest", description="rest: no automatic squeeze to P_init -- the operator starts each trial (the paper)")
    operator: Literal["model", "keyboard"] = Field(
        "model", description="who squeezes a simulated trigger: the operator model or a person at the keyboard")
    keyboard_step: Annotated[float, Field(gt=0, le=0.5)] = Field(
        0.005, description="keyboard operator: trigger change per press of up/down or k/j")
    keyboard_big_step: Annotated[float, Field(gt=0, le=1)] = Field(
        0.05, description="keyboard operator: trigger change per press of page up/down or K/J")


class ManualConfig(Strict):
    """Manual trials: people squeeze the instrumented bottle by hand (protocols/manual.py)."""

    trial_s: PositiveFloat = Field(10.0, description="length of one manual trial (s)")
    people: int = Field(5, ge=1, description="people, each with a full bottle, when --people is not given")
    poll_s: Annotated[float, Field(gt=0, le=0.5)] = Field(
        0.05, description="how often the recorder collects the bottle's notifications (s)")


class AgentsCfg(Strict):
    pi: PIConfig = PIConfig()
    constant: ConstantConfig = ConstantConfig()
    act: ACTConfig = ACTConfig()
    teleop: TeleopConfig = TeleopConfig()
    manual: ManualConfig = ManualConfig()


class EpisodesCfg(Strict):
    image_compression: Literal["none", "lzf", "gzip"] = "lzf"
    flush_every: int = Field(150, ge=1, description="control steps buffered before a write (150 = 10 s)")


class Config(Strict):
    seed: int = 0
    rig: RigConfig = RigConfig()
    sim: SimConfig = SimConfig()
    protocol: ProtocolCfg = ProtocolCfg()
    safety: SafetyCfg = SafetyCfg()
    agents: AgentsCfg = AgentsCfg()
    episodes: EpisodesCfg = EpisodesCfg()
    #: where the config came from (the TOML file), for messages; not part of the saved config
    _source: str = PrivateAttr("the defaults")

    @property
    def source(self) -> str:
        return self._source

    def __eq__(self, other: object) -> bool:
        # Two configs are equal when their settings are; where they were read from is not a setting.
        return isinstance(other, Config) and self.model_dump() == other.model_dump()

    __hash__ = None  # type: ignore[assignment]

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
        return dump_toml(self.model_dump(mode="json"))


# ---------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------


def default_rig_path() -> Path:
    return Path(str(resources.files("squeezelab.data") / "rigs" / "sim.toml"))


def shipped_rig(name: str) -> Path:
    return Path(str(resources.files("squeezelab.data") / "rigs" / f"{name}.toml"))


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config file ({e.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (UTF-8) file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def _bottle_preset(name: str) -> dict[str, Any] | None:
    p = resources.files("squeezelab.data") / "bottles" / f"{name}.toml"
    if not p.is_file():
        return None
    return tomllib.loads(p.read_text(encoding="utf-8"))


def bottle_presets() -> list[str]:
    d = resources.files("squeezelab.data") / "bottles"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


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


def _format_error(err: ValidationError, source: str) -> str:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"] if not (isinstance(p, str) and p in _DRIVER_TAGS))
    if first["type"] == "extra_forbidden":
        msg = f"unknown key '{loc}'"
    elif first["type"] == "union_tag_invalid":
        ctx = first.get("ctx", {})
        msg = f"{loc}: unknown driver {ctx.get('tag')!r} (expected one of {ctx.get('expected_tags')})"
    else:
        got = first.get("input")
        shown = "" if isinstance(got, dict) else f" (got {got!r})"
        msg = f"{loc}: {first['msg']}{shown}"
    more = len(err.errors()) - 1
    return f"{source}: {msg}" + (f" [and {more} more]" if more else "")


_DRIVER_TAGS = {"none", "sim", "ble", "kern", "magtouch", "realsense", "schunk", "ur3", "gello"}


def load_config(
    path: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
    sets: list[str] | None = None,
) -> Config:
    """Load the effective config: defaults <- TOML file <- overrides <- ``--set`` items."""
    p = Path(path) if path is not None else default_rig_path()
    data = _read_toml(p)
    source = str(p)
    # A bottle preset supplies the whole [sim.bottle] table; keys in the file win.
    bottle = data.get("sim", {}).get("bottle", {}) if isinstance(data.get("sim"), dict) else {}
    if isinstance(bottle, dict) and "preset" in bottle:
        preset = _bottle_preset(str(bottle["preset"]))
        if preset is None:
            raise ConfigError(
                f"{source}: sim.bottle.preset: unknown preset {bottle['preset']!r} "
                f"(known: {', '.join(bottle_presets())})"
            )
        data["sim"]["bottle"] = deep_merge(preset, bottle)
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


# ---------------------------------------------------------------------------
# A small TOML writer for `config show` (tomllib only reads)
# ---------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else json.dumps(k)


def dump_toml(data: dict[str, Any], prefix: str = "") -> str:
    lines: list[str] = []
    tables: list[tuple[str, dict]] = []
    for k, v in data.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    out = "\n".join(lines)
    for k, v in tables:
        name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
        body = dump_toml(v, name)
        scalars = any(not isinstance(x, dict) for x in v.values() if x is not None)
        head = f"[{name}]\n" if scalars or not v else ""
        out += ("\n\n" if out else "") + head + body
    return out.strip("\n") + "\n" if prefix == "" else out
