"""The simulator's parameters (``[sim]``): the bottle and its liquid, the device models, the people.

Grouped as the config reads them: ``sim.bottle`` (a preset from
``data/bottles/``, keys in the config override it), ``sim.devices`` (the
timing and noise of each simulated twin), ``sim.operator`` (the simulated
teleoperator of the ``sim-operator`` trigger) and ``sim.hand`` (the simulated
people of the ``sim`` hand).  Which devices are simulated is the rig's
business (``[rig.<kind>] driver``), not this section's.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from squeezelab.settings import Finite, Fraction, Pair, Strict

# Every number here is finite and inside a physical range (see squeezelab.settings): wide enough
# for any bottle, liquid and device a lab could model, narrow enough that a typo (1e9, -1, nan)
# is refused when the config loads instead of blowing up the simulation.  Shared ends:
LOG_SD = Finite(ge=0, le=5)          # a log-normal spread: exp(5) = x150 is already no aim at all
LATENCY = Finite(ge=0, le=10)        # a device's delay (s): ten seconds is a dead device, not a slow one
RATE = Finite(gt=0, le=10_000)       # a device's sample rate (Hz): 10 kHz is beyond every sensor here
TAU = Finite(gt=0, le=3600)          # a time constant (s)
WAIT = Finite(ge=0, le=3600)         # a duration that may be 0 (s)
GRAMS = Finite(gt=0, le=50_000)      # a mass on the scale (g): 50 kg is beyond any squeeze bottle
TRIGGER = Finite(ge=0, le=1)         # a trigger position or step (0 released .. 1 fully squeezed)
TRIGGER_SPEED = Finite(gt=0, le=100)  # a trigger speed (1/s): 100/s crosses the travel in 10 ms
STRATEGY = tuple[Finite(ge=0, le=1), Finite(ge=0, le=1), Finite(ge=0, le=1), Finite(ge=0, le=1)]  # four chances


class LiquidConfig(Strict):
    """A yield-stress, shear-thinning liquid (Herschel-Bulkley)."""

    name: str = "water + 2 wt% xanthan gum"
    density_g_ml: Finite(gt=0, le=20) = Field(1.0, description="g/mL; mercury is 13.5")
    yield_stress_pa: Finite(ge=0, le=10_000) = Field(20.0, description="Pa; pastes reach a few kPa")
    consistency_pa_sn: Finite(gt=0, le=100_000) = Field(
        3.65, description="K in tau = tau_y + K * rate^n (Pa s^n); honey ~10, stiff pastes ~1000s")
    flow_index: Finite(gt=0, le=1) = Field(0.5, description="n: 1 Newtonian, below 1 shear-thinning")
    surface_tension_n_m: Finite(ge=0, le=1) = Field(0.07, description="N/m; mercury is 0.49")


class OrificeConfig(Strict):
    """The bottle's opening: a short nozzle with no valve."""

    diameter_mm: Finite(gt=0, le=100) = Field(2.4, description="mm; narrower than the bottle")
    length_mm: Finite(gt=0, le=500) = Field(6.0, description="mm")
    discharge_coeff: Finite(gt=0, le=1) = Field(0.8, description="0 would let nothing out")


class DisturbanceConfig(Strict):
    resistance_sigma: LOG_SD = Field(0.03, description="log-sd of the flow-resistance fluctuation")
    resistance_tau_s: TAU = 1.0
    bubble_rate_hz: Finite(ge=0, le=100) = Field(0.08, description="air pockets passing the opening")
    bubble_duration_s: Finite(gt=0, le=60) = 0.2
    bubble_gain: Finite(gt=0, le=1000) = Field(4.0, description="conductance multiplier while a bubble passes")
    air_ingress_pa: Finite(gt=0, le=100_000) = Field(
        250.0, description="under-pressure at which air is sucked in (Pa; at most 1 bar)")
    atmosphere_drift_pa: Finite(ge=0, le=10_000) = Field(
        30.0, description="slow weather drift of atmospheric pressure (Pa; weather moves a few kPa)")


class BottleConfig(Strict):
    """One squeeze bottle and its filling.  A preset names a complete set."""

    preset: str = "condiment-xanthan"
    diameter_mm: Finite(gt=0, le=500) = Field(
        64.0, description="mm; the grasp and the opening are checked against it (squeezelab.config)")
    volume_ml: Finite(gt=0, le=20_000) = Field(350.0, description="mL; a 20 L canister is no squeeze bottle")
    squeeze_length_mm: Finite(gt=0, le=1000) = Field(55.0, description="effective length of wall the fingers deform")
    squeeze_exponent: Finite(ge=1, le=3) = Field(1.3, description="p in V_sq ~ (d + d0)^p")
    squeeze_offset_mm: Finite(ge=0, le=100) = Field(0.5, description="d0: the wall's initial give")
    wall_compliance_ml_kpa: Finite(ge=0, le=1000) = Field(2.0, description="volume the walls give per kPa inside")
    wall_stiffness_n_mm: Finite(gt=0, le=10_000) = Field(0.35, description="contact force per mm of squeeze (walls)")
    fill_g: GRAMS = Field(262.0, description="liquid in a full bottle (g); at most what the bottle holds")
    fill_jitter_g: Finite(ge=0, le=50_000) = 6.0
    residual_g: Finite(ge=0, le=50_000) = Field(
        10.0, description="liquid that clings to the walls and never leaves; less than the fill")
    empty_mass_g: GRAMS = 38.0
    settle_tau_s: TAU = Field(0.9, description="liquid running down to the cap after inversion")
    equalise_tau_s: TAU = Field(0.15, description="air exchange through the opening when upright")
    drop_height_m: Finite(gt=0, le=10) = Field(0.18, description="opening above the scale pan (m)")
    liquid: LiquidConfig = Field(default_factory=LiquidConfig)
    orifice: OrificeConfig = Field(default_factory=OrificeConfig)
    disturbances: DisturbanceConfig = Field(default_factory=DisturbanceConfig)

    @model_validator(mode="after")
    def _holds_its_fill(self) -> "BottleConfig":
        # The numbers only make sense against each other: a bottle holds its fill, keeps less than
        # it on its walls, and its opening is narrower than itself.
        holds = self.volume_ml * self.liquid.density_g_ml
        if self.fill_g > holds:
            raise ValueError(f"fill_g ({self.fill_g:g} g) is more than the bottle holds: volume_ml x "
                             f"liquid.density_g_ml = {holds:g} g")
        if self.residual_g >= self.fill_g:
            raise ValueError(f"residual_g ({self.residual_g:g} g) must be less than fill_g ({self.fill_g:g} g)")
        if self.orifice.diameter_mm >= self.diameter_mm:
            raise ValueError(f"orifice.diameter_mm ({self.orifice.diameter_mm:g} mm) must be narrower than the "
                             f"bottle's diameter_mm ({self.diameter_mm:g} mm)")
        return self


class PressureModelConfig(Strict):
    """MS5803-14BA behind an nRF52840 BLE link."""

    rate_hz: RATE = 50.0
    rate_jitter: Fraction = 0.05
    latency_s: LATENCY = 0.015
    latency_jitter_s: LATENCY = 0.005
    noise_pa: Finite(ge=0, le=100_000) = Field(20.0, description="MS5803-14BA at OSR 4096: 0.2 mbar RMS")
    quantum_pa: Finite(ge=0, le=100_000) = Field(10.0, description="0.1 mbar output resolution")
    drop_prob: Finite(ge=0, lt=1) = Field(0.005, description="share of samples lost (1: the sensor is never heard)")
    offset_pa: Finite(ge=-200_000, le=200_000) = Field(
        0.0, description="sensor offset (cancels in P - P_rest); at most 2 bar either way")


class ScaleModelConfig(Strict):
    rate_min_hz: Finite(gt=0, le=1000) = Field(3.0, description="a lab scale reports a few to ~100 times a second")
    rate_max_hz: Finite(gt=0, le=1000) = 4.0
    quantum_g: Finite(gt=0, le=1000) = 0.1
    settle_tau_s: TAU = 0.25
    noise_g: Finite(ge=0, le=1000) = 0.02
    latency_s: LATENCY = 0.02
    unstable_rate_g_s: Finite(gt=0, le=10_000) = Field(0.3, description="weight change above which readings are unstable")

    @model_validator(mode="after")
    def _rates(self) -> "ScaleModelConfig":
        if self.rate_min_hz > self.rate_max_hz:
            raise ValueError(f"rate_min_hz ({self.rate_min_hz:g}) must not exceed rate_max_hz ({self.rate_max_hz:g})")
        return self


class GripperModelConfig(Strict):
    resolution_mm: Finite(gt=0, le=10) = 0.01
    max_speed_mm_s: Finite(gt=0, le=1000) = Field(55.0, description="mm/s; 1 m/s is beyond any gripper")
    latency_s: LATENCY = 0.012
    tau_s: Finite(gt=0, le=10) = Field(0.03, description="position loop lag")
    min_width_mm: Finite(ge=0, le=1000) = 0.0
    max_width_mm: Finite(gt=0, le=1000) = Field(82.9, description="mm; wider than min_width_mm")
    rate_hz: RATE = 20.0

    @model_validator(mode="after")
    def _widths(self) -> "GripperModelConfig":
        if self.min_width_mm >= self.max_width_mm:
            raise ValueError(f"min_width_mm ({self.min_width_mm:g}) must be less than max_width_mm "
                             f"({self.max_width_mm:g})")
        return self


class TactileModelConfig(Strict):
    rate_hz: RATE = 30.0
    noise_n: Finite(ge=0, le=1000) = 0.015
    drift_n_sqrt_s: Finite(ge=0, le=1000) = 0.003
    pad_area_mm2: Finite(gt=0, le=100_000) = Field(144.0, description="mm^2; 0.1 m^2 is no fingertip")
    latency_s: LATENCY = 0.01


class ArmModelConfig(Strict):
    # Durations of the arm's moves (s): ten minutes is longer than any move of a lab arm.
    grasp_s: Finite(gt=0, le=600) = 3.0
    lift_s: Finite(gt=0, le=600) = 2.0
    turn_s: Finite(gt=0, le=600) = 2.0
    place_s: Finite(gt=0, le=600) = 3.0
    jitter: Fraction = 0.05


class CameraModelConfig(Strict):
    latency_s: LATENCY = 0.03
    noise: Finite(ge=0, le=255) = Field(3.0, description="pixel noise, 8-bit levels (at most the whole 0..255)")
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

    target_flow_g_s: Finite(gt=0, le=1000) = Field(1.0, description="the lowest constant stream the operator aims for (g/s)")
    target_sd: LOG_SD = Field(0.12, description="log-sd of that aim from trial to trial")
    break_flow_g_s: Finite(gt=0, le=1000) = Field(0.45, description="below this flow the stream breaks into drops")
    delay_s: LATENCY = Field(0.25, description="perception delay: the stream judged is this old (s)")
    delay_jitter_s: LATENCY = Field(0.05, description="sd of that delay from one judgement to the next (s)")
    judge_sd: LOG_SD = Field(0.12, description="log-sd of the multiplicative noise on the judged flow")
    interval_s: Pair(gt=0, le=600) = Field((0.3, 1.0), description="time between two corrections, uniform in [low, high] (s)")
    gain_per_g_s: Finite(ge=0, le=10) = Field(0.015, description="size of a correction per g/s of judged error")
    gain_sd: LOG_SD = Field(0.3, description="log-sd of one correction's size around gain x error")
    attention_sd: LOG_SD = Field(0.4, description="log-sd of the operator's gain from trial to trial")
    deadband_g_s: Finite(ge=0, le=1000) = Field(0.05, description="judged errors smaller than this are left alone (g/s)")
    max_correction: Finite(gt=0, le=1) = Field(0.03, description="the largest single correction of the finger")
    rate_prior_per_s: Finite(ge=0, le=100) = Field(0.012, description="steady squeeze speed the operator starts a trial with (1/s)")
    rate_gain: Finite(ge=0, le=100) = Field(0.004, description="change of that steady speed per g/s of judged error, per correction (1/s)")
    rate_max_per_s: TRIGGER_SPEED = Field(0.1, description="the steady squeeze speed never exceeds this (1/s)")
    finger_hz: Finite(gt=0, le=100) = Field(3.0, description="natural frequency of the finger on the trigger (Hz)")
    finger_damping: Finite(gt=0, le=100) = Field(0.55, description="damping ratio of the finger: below 1, every correction overshoots")
    tremor: TRIGGER = Field(0.0008, description="amplitude of the physiological tremor")
    tremor_hz: Finite(gt=0, le=100) = Field(9.0, description="frequency of the tremor (Hz)")
    drift_sd: TRIGGER = Field(0.002, description="sd of the slow wander of the finger")
    drift_tau_s: TAU = Field(2.0, description="time constant of that wander (s)")
    start_after_s: WAIT = Field(
        4.0, description="starts this long after the bottle hangs inverted (the protocol settles 3 s, reads P_rest 0.5 s)")
    start_jitter_s: WAIT = Field(0.3, description="sd of that start (s)")
    first_start: Literal["zero", "high"] = Field("zero", description="how the first trial of a run starts; then they alternate")
    search_rate_per_s: TRIGGER_SPEED = Field(0.04, description="from zero flow: squeeze at this speed until a stream shows (1/s)")
    high_factor: Finite(gt=0, le=100) = Field(1.6, description="from high: squeeze quickly to this multiple of the aimed flow ...")
    high_rate_per_s: TRIGGER_SPEED = Field(0.2, description="... at this trigger speed (1/s) ...")
    high_hold_s: WAIT = Field(0.4, description="... and hold it this long before backing off (s)")
    min_trial_s: WAIT = Field(
        2.0, description="a squeeze shorter than this (the bottle turned back at once: empty) is not a trial")

    @field_validator("interval_s")
    @classmethod
    def _interval(cls, v: tuple[float, float]) -> tuple[float, float]:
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

    rate_hz: RATE = Field(100.0, description="how often the hand is updated (Hz)")
    turn_s: Finite(gt=0, le=600) = Field(1.0, description="a person turns the bottle over in this long (s)")
    skill_jitter: Finite(ge=0, le=1) = Field(0.05, description="random part of each person's skill (0 worst .. 1 best)")
    reaction_s: Pair(ge=0, le=600) = Field((0.2, 0.5), description="from the start prompt to the first squeeze (s), best .. worst")
    target_flow_g_s: Pair(gt=0, le=1000) = Field((2.5, 6.0), description="the flow a person aims for (g/s), best .. worst (the skilled aim lower)")
    target_person_sd: LOG_SD = Field(0.15, description="log-sd of that aim from person to person")
    target_sd: LOG_SD = Field(0.15, description="log-sd of a person's aim from trial to trial")
    delay_s: Pair(ge=0, le=10) = Field((0.25, 0.45), description="perception delay (s), best .. worst")
    judge_sd: Pair(ge=0, le=5) = Field((0.11, 0.25), description="log-sd of the noise on the judged flow, best .. worst")
    interval_s: Pair(gt=0, le=600) = Field((0.5, 1.5), description="time between corrections of the best person, uniform in [low, high] (s)")
    slowness: Pair(gt=0, le=100) = Field((1.0, 1.8), description="factor on those intervals, best .. worst (a hand needs more force)")
    gain_ml_per_g_s: Pair(ge=0, le=1000) = Field((1.0, 2.6), description="squeeze change per g/s of judged error (mL), best .. worst")
    gain_sd: LOG_SD = Field(0.35, description="log-sd of one correction's size")
    min_step_ml: Pair(ge=0, le=1000) = Field((0.3, 1.2), description="the smallest correction a hand makes (mL), best .. worst")
    rate_gain: Finite(ge=0, le=1000) = Field(0.15, description="change of the steady squeeze rate per g/s of error, per correction (mL/s)")
    rate_prior: Pair(ge=0, le=100) = Field((0.8, 0.5), description="steady squeeze rate at the start, as a share of the aimed flow, best .. worst")
    hand_tau_s: Pair(gt=0, le=60) = Field((0.12, 0.25), description="lag of the hand behind the intended squeeze (s), best .. worst")
    max_speed_ml_s: Pair(gt=0, le=10_000) = Field((25.0, 12.0), description="fastest squeeze or correction (mL/s), best .. worst")
    release_tau_s: Finite(gt=0, le=60) = Field(0.1, description="letting go: the hand opens (and the walls spring back) this fast (s)")
    tremor_ml: Pair(ge=0, le=1000) = Field((0.1, 0.35), description="amplitude of the tremor (mL), best .. worst")
    tremor_hz: Finite(gt=0, le=100) = Field(8.0, description="frequency of the tremor (Hz)")
    drift_ml: Pair(ge=0, le=1000) = Field((0.08, 0.5), description="sd of the slow wander of the grip (mL), best .. worst")
    drift_tau_s: TAU = Field(1.5, description="time constant of that wander (s)")
    search_ml_s: Finite(gt=0, le=10_000) = Field(10.0, description="from zero flow: squeeze at this rate until a stream shows (mL/s)")
    break_flow_g_s: Finite(gt=0, le=1000) = Field(0.45, description="below this flow the stream breaks into drops (g/s)")
    max_squeeze_ml: Finite(gt=0, le=20_000) = Field(150.0, description="the most a hand can squeeze out of the bottle's volume (mL)")
    strategy_best: STRATEGY = Field(
        (0.8, 0.0, 0.1, 0.1), description="chances of steady, pulsing, ramp, over-squeeze-then-relax for the best person")
    strategy_worst: STRATEGY = Field(
        (0.25, 0.3, 0.25, 0.2), description="the same for the least skilled person")
    pulse_hz: Pair(gt=0, le=100) = Field((0.6, 1.5), description="pumping frequency of the pulsing strategy, uniform (Hz)")
    pulse_ml: Pair(gt=0, le=1000) = Field((1.5, 8.0), description="pumping depth, uniform (mL)")
    ramp_error: Pair(gt=0, le=100) = Field((0.6, 1.6), description="ramp strategy: the steady rate guessed, as a share of the aimed flow")
    ramp_interval_s: Pair(gt=0, le=600) = Field((2.5, 4.0), description="ramp strategy: the rare corrections come this far apart (s)")
    over_factor: Finite(gt=0, le=100) = Field(1.8, description="over-squeeze: first squeeze to this multiple of the aimed flow ...")
    over_hold_s: WAIT = Field(0.5, description="... hold it this long, then relax into steady squeezing (s)")
    fatigue_trial: Finite(ge=0, le=100) = Field(0.5, description="tremor and wander grow by this share over a 10 s trial")
    fatigue_bottle: Finite(ge=0, le=100) = Field(0.08, description="tremor, wander and slowness grow by this share per trial of the bottle")
    sag_ml_s: Finite(ge=0, le=1000) = Field(0.3, description="a tired grip relaxes at up to this rate, for the person to correct (mL/s)")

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
    atmosphere_pa: Finite(ge=10_000, le=200_000) = Field(
        101325.0, description="Pa; from a high mountain (~30 kPa at 9 km) to a pressurised room: 10..200 kPa")
    dt_max_s: Finite(gt=0, le=0.05) = 0.02
    bottle: BottleConfig = Field(default_factory=BottleConfig)
    devices: DeviceModelsConfig = Field(default_factory=DeviceModelsConfig)
    operator: OperatorModelConfig = Field(default_factory=OperatorModelConfig)
    hand: HandModelConfig = Field(default_factory=HandModelConfig)
