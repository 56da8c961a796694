"""The simulator's parameters (``[sim]``): the bottle and its liquid, the device models, the people.

Grouped as the config reads them: ``sim.bottle`` (a preset from
``data/bottles/``, keys in the config override it), ``sim.devices`` (the
timing and noise of each simulated twin), ``sim.operator`` (the simulated
teleoperator of the ``sim-operator`` trigger) and ``sim.hand`` (the simulated
people of the ``sim`` hand).  Which devices are simulated is the rig's
business (``[rig.<kind>] driver``), not this section's.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from squeezelab.settings import Fraction, NonNegFloat, PositiveFloat, Span, Strict


class LiquidConfig(Strict):
    """A yield-stress, shear-thinning liquid (Herschel-Bulkley)."""

    name: str = "water + 2 wt% xanthan gum"
    density_g_ml: PositiveFloat = 1.0
    yield_stress_pa: NonNegFloat = 20.0
    consistency_pa_sn: PositiveFloat = 3.65       # K in tau = tau_y + K * rate^n
    flow_index: Annotated[float, Field(gt=0, le=1)] = 0.5
    surface_tension_n_m: NonNegFloat = 0.07


class OrificeConfig(Strict):
    """The bottle's opening: a short nozzle with no valve."""

    diameter_mm: PositiveFloat = 2.4
    length_mm: PositiveFloat = 6.0
    discharge_coeff: Fraction = 0.8


class DisturbanceConfig(Strict):
    resistance_sigma: NonNegFloat = Field(0.03, description="log-sd of the flow-resistance fluctuation")
    resistance_tau_s: PositiveFloat = 1.0
    bubble_rate_hz: NonNegFloat = Field(0.08, description="air pockets passing the opening")
    bubble_duration_s: PositiveFloat = 0.2
    bubble_gain: PositiveFloat = Field(4.0, description="conductance multiplier while a bubble passes")
    air_ingress_pa: PositiveFloat = Field(250.0, description="under-pressure at which air is sucked in")
    atmosphere_drift_pa: NonNegFloat = Field(30.0, description="slow weather drift of atmospheric pressure")


class BottleConfig(Strict):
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
    liquid: LiquidConfig = Field(default_factory=LiquidConfig)
    orifice: OrificeConfig = Field(default_factory=OrificeConfig)
    disturbances: DisturbanceConfig = Field(default_factory=DisturbanceConfig)


class PressureModelConfig(Strict):
    """MS5803-14BA behind an nRF52840 BLE link."""

    rate_hz: PositiveFloat = 50.0
    rate_jitter: Fraction = 0.05
    latency_s: NonNegFloat = 0.015
    latency_jitter_s: NonNegFloat = 0.005
    noise_pa: NonNegFloat = Field(20.0, description="MS5803-14BA at OSR 4096: 0.2 mbar RMS")
    quantum_pa: NonNegFloat = Field(10.0, description="0.1 mbar output resolution")
    drop_prob: Fraction = 0.005
    offset_pa: float = Field(0.0, description="sensor offset (cancels in P - P_rest)")


class ScaleModelConfig(Strict):
    rate_min_hz: PositiveFloat = 3.0
    rate_max_hz: PositiveFloat = 4.0
    quantum_g: PositiveFloat = 0.1
    settle_tau_s: PositiveFloat = 0.25
    noise_g: NonNegFloat = 0.02
    latency_s: NonNegFloat = 0.02
    unstable_rate_g_s: PositiveFloat = Field(0.3, description="weight change above which readings are unstable")


class GripperModelConfig(Strict):
    resolution_mm: PositiveFloat = 0.01
    max_speed_mm_s: PositiveFloat = 55.0
    latency_s: NonNegFloat = 0.012
    tau_s: PositiveFloat = Field(0.03, description="position loop lag")
    min_width_mm: NonNegFloat = 0.0
    max_width_mm: PositiveFloat = 82.9
    rate_hz: PositiveFloat = 20.0


class TactileModelConfig(Strict):
    rate_hz: PositiveFloat = 30.0
    noise_n: NonNegFloat = 0.015
    drift_n_sqrt_s: NonNegFloat = 0.003
    pad_area_mm2: PositiveFloat = 144.0
    latency_s: NonNegFloat = 0.01


class ArmModelConfig(Strict):
    grasp_s: PositiveFloat = 3.0
    lift_s: PositiveFloat = 2.0
    turn_s: PositiveFloat = 2.0
    place_s: PositiveFloat = 3.0
    jitter: Fraction = 0.05


class CameraModelConfig(Strict):
    latency_s: NonNegFloat = 0.03
    noise: NonNegFloat = Field(3.0, description="pixel noise, 8-bit levels")
    brightness_jitter: Fraction = 0.06


class DeviceModelsConfig(Strict):
    pressure: PressureModelConfig = Field(default_factory=PressureModelConfig)
    scale: ScaleModelConfig = Field(default_factory=ScaleModelConfig)
    gripper: GripperModelConfig = Field(default_factory=GripperModelConfig)
    tactile: TactileModelConfig = Field(default_factory=TactileModelConfig)
    arm: ArmModelConfig = Field(default_factory=ArmModelConfig)
    camera: CameraModelConfig = Field(default_factory=CameraModelConfig)


class OperatorModelConfig(Strict):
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


class HandModelConfig(Strict):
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
    def _check(self) -> "HandModelConfig":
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
    bottle: BottleConfig = Field(default_factory=BottleConfig)
    devices: DeviceModelsConfig = Field(default_factory=DeviceModelsConfig)
    operator: OperatorModelConfig = Field(default_factory=OperatorModelConfig)
    hand: HandModelConfig = Field(default_factory=HandModelConfig)
