"""The physical model of the instrumented squeeze bottle.

(Over 400 lines on purpose: one model -- gas, walls, liquid, orientation, disturbances -- whose
parts share state every step; split, it would read worse.)

Everything here is plain arithmetic on floats: the model is stepped a few
hundred times per simulated second, so it avoids numpy in the inner loop.

The model
---------
*Bottle.*  A cylinder of inner diameter ``D`` and volume ``V0`` with a flip-top
cap holding the pressure sensor and a small opening with no valve.  The
fingers squeeze it across; at a squeeze depth ``d = D - w`` (``w`` the gripper
opening) the enclosed volume falls by

    V_sq(d) = pi/4 * L * D^2 * [((d + d0) / D)^p - (d0 / D)^p]

-- for ``p = 2, d0 = 0`` exactly the area lost when a circle of fixed
perimeter is pressed into a stadium of height ``w``, times the length ``L`` of
wall the fingers deform.  The walls also give with the pressure inside
(compliance ``C_w``): ``V = V0 - V_sq - V_hand + C_w (P - P_atm)``.

*Air.*  The headspace obeys the gas law at constant temperature,
``P * V_air = A`` with ``A`` the amount of air (Pa * mL).  Given ``A``, the liquid
volume and the squeeze, the pressure is the positive root of a quadratic.

*Liquid.*  Water with 2 wt% xanthan gum: a Herschel-Bulkley fluid
(yield stress ``tau_y``, consistency ``K``, flow index ``n < 1``).  Through the
nozzle (diameter ``d_o``, length ``L_o``) the pressure needed for a flow ``Q`` is

    dP(Q) = 4 gamma / d_o                             (meniscus at the tip)
          + (2 L_o / R) * (tau_y + K * gdot_w(Q)^n)     (wall shear in the nozzle)
          + rho/2 * (Q / (C_d * A_o))^2                 (jet inertia)

with ``gdot_w = Q (3n + 1) / (pi n R^3)``.  Below the yield pressure
``dP(0+)`` nothing flows.  The driving pressure is the pressure at the opening
above atmospheric: the air pressure plus the hydrostatic head of the liquid
column, which falls as the bottle empties.

*Orientation.*  Inverted, the liquid runs down to the cap (time constant
``settle_tau``) and seals the opening: the air is trapped and only liquid can
leave.  A freshly inverted bottle drips until the pressure at the opening
falls to the yield pressure -- so the resting pressure ``P_rest`` sits at the
yield pressure whatever the fill level, and a setpoint relative to it asks for
the same flow from a full and a nearly empty bottle.  Upright, the opening is
in the air and the headspace equalises with the atmosphere (``equalise_tau``);
releasing the squeeze then draws air in.  Turned upright with liquid left, the
sensor reads the atmosphere; inverted, atmosphere plus the head -- the
empty-bottle check.

*Disturbances.*  A slow log-normal fluctuation of the nozzle's conductance
(Ornstein-Uhlenbeck), occasional air pockets that pass the opening (air leaves
instead of liquid for a moment: a pressure dip and a spurt), air sucked in as
bubbles when the opening sees more than ``air_ingress`` under-pressure, and a
slow weather drift of the atmosphere.

*Stream and scale.*  What leaves the nozzle falls ``drop_height`` onto the
scale pan (``sqrt(2 h / g)`` later) and presses on it with its momentum.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
import numpy as np

from squeezelab.config import BottleConfig, SimConfig
from squeezelab.sim.randoms import Randoms

G = 9.81


def smoothstep(x: float) -> float:
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * (3.0 - 2.0 * x)


class FlowLaw:
    """Steady flow (mL/s) of the liquid through the nozzle for a driving pressure (Pa).

    ``dP(Q)`` is monotonic, so it is tabulated once and inverted by linear
    interpolation on a uniform pressure grid.
    """

    def __init__(self, bottle: BottleConfig, p_max: float = 40_000.0, step: float = 2.0) -> None:
        liq, ori = bottle.liquid, bottle.orifice
        r = ori.diameter_mm / 2000.0               # m
        length = ori.length_mm / 1000.0
        area = math.pi * r * r
        n, k, tau_y = liq.flow_index, liq.consistency_pa_sn, liq.yield_stress_pa
        rho = liq.density_g_ml * 1000.0            # kg/m^3
        self.p_meniscus = 4.0 * liq.surface_tension_n_m / (2.0 * r)
        self.p_yield_shear = 2.0 * length / r * tau_y
        self.p_threshold = self.p_meniscus + self.p_yield_shear

        def dp_of_q(q: np.ndarray) -> np.ndarray:
            gdot = q * (3 * n + 1) / (math.pi * n * r**3)
            visc = 2.0 * length / r * (tau_y + k * gdot**n)
            inert = 0.5 * rho * (q / (ori.discharge_coeff * area)) ** 2
            return self.p_meniscus + visc + inert

        q = np.concatenate([[0.0], np.logspace(-14, -3, 6000)])   # m^3/s
        dp = dp_of_q(q)
        dp[0] = self.p_threshold
        self.step = step
        grid = np.arange(0.0, p_max + step, step)
        qml = np.interp(grid, dp, q * 1e6, left=0.0)               # mL/s
        qml[grid <= self.p_threshold] = 0.0
        self._table = qml.tolist()
        self._n = len(self._table) - 1
        self._dp_of_q = dp_of_q

    def __call__(self, dp: float) -> float:
        if dp <= self.p_threshold:
            return 0.0
        x = dp / self.step
        i = int(x)
        if i >= self._n:
            return self._table[-1]
        f = x - i
        t = self._table
        return t[i] + (t[i + 1] - t[i]) * f

    def pressure_for(self, q_ml_s: float) -> float:
        """Driving pressure (Pa) that gives ``q_ml_s`` (for calibration and docs)."""
        return float(self._dp_of_q(np.array([q_ml_s * 1e-6]))[0])


@dataclass
class GripperMotion:
    """The simulated gripper's actual opening (its firmware's position loop)."""

    width: float
    target: float
    speed: float
    max_speed: float
    tau: float
    w_lo: float
    w_hi: float

    def step(self, dt: float) -> None:
        err = self.target - self.width
        if err == 0.0:
            return
        v = min(self.speed, self.max_speed)
        # Rate-limited first-order tracking: fast far away, smooth at the end.
        move = err * min(1.0, dt / self.tau) if self.tau > 0 else err
        lim = v * dt
        if move > lim:
            move = lim
        elif move < -lim:
            move = -lim
        w = self.width + move
        self.width = self.w_lo if w < self.w_lo else (self.w_hi if w > self.w_hi else w)
        if abs(self.target - self.width) < 1e-4:
            self.width = self.target


class BottleWorld:
    """State and time integration of the bottle, its liquid, the gripper and the scale pan."""

    def __init__(self, cfg: SimConfig, rng: Randoms, t0: float = 0.0) -> None:
        self.cfg = cfg
        b = cfg.bottle
        self.b = b
        self.rng = rng
        self.flow_law = FlowLaw(b)
        self.t = t0
        self.dt_max = cfg.dt_max_s
        self.rho = b.liquid.density_g_ml
        self.area_mm2 = math.pi * (b.diameter_mm / 2) ** 2
        self.fall_s = math.sqrt(2 * b.drop_height_m / G)
        self.impact_v = math.sqrt(2 * G * b.drop_height_m)
        self._sq_c = math.pi / 4 * b.squeeze_length_mm * b.diameter_mm**2 / 1000.0   # mL
        self._sq_p = b.squeeze_exponent
        self._sq_d0 = b.squeeze_offset_mm / b.diameter_mm
        self._sq_base = self._sq_d0**self._sq_p
        self._a = b.wall_compliance_ml_kpa / 1000.0     # mL / Pa

        gcfg = cfg.devices.gripper
        self.gripper = GripperMotion(
            width=gcfg.max_width_mm, target=gcfg.max_width_mm, speed=gcfg.max_speed_mm_s,
            max_speed=gcfg.max_speed_mm_s, tau=gcfg.tau_s, w_lo=gcfg.min_width_mm, w_hi=gcfg.max_width_mm,
        )
        self._pending_cmds: deque[tuple[float, float, float]] = deque()

        # Inputs other than the gripper
        self.hand_ml = 0.0               # volume squeezed by a hand (manual trials)
        self.external_width: float | None = None   # opening from a real gripper, when mixed
        self.orient = 0.0                # 0 upright .. 1 inverted
        self._turn: tuple[float, float, float, float] | None = None   # t0, t1, s0, s1


        self.p_atm0 = cfg.atmosphere_pa
        self.p_atm = cfg.atmosphere_pa
        self._atm_x = 0.0
        self._atm_t = t0
        self._atm_next = t0
        self._log_g = 0.0
        self.bubble_until = -1.0
        self.bubbles = 0
        self.ingress_ml = 0.0

        # Constants of the inner loop
        self.dt_quiet = max(self.dt_max, 0.05)
        self._residual_ml = b.residual_g / self.rho
        self._settle_tau = b.settle_tau_s
        self._eq_tau = b.equalise_tau_s
        self._dist = b.disturbances
        self._res_sigma = b.disturbances.resistance_sigma
        self._res_inv_tau = 1.0 / b.disturbances.resistance_tau_s
        self._atm_drift = b.disturbances.atmosphere_drift_pa
        self._bubble_rate = b.disturbances.bubble_rate_hz
        self._ingress = b.disturbances.air_ingress_pa
        self._impact_k = self.impact_v / G
        # rho * g * h per mL of free liquid (Pa / mL), h = V / area
        self._head_k = self.rho * 1000.0 * G * (1000.0 / self.area_mm2) / 1000.0
        self._quiet = False
        self._p_hist: deque[tuple[float, float]] = deque(maxlen=12)
        self.p_open = cfg.atmosphere_pa
        self.falling: deque[tuple[float, float]] = deque()
        self.pan_g = 0.0
        self.impact_g = 0.0
        self.dispensed_g = 0.0           # total that left the nozzle (for mass balance)
        self.bottle_index = 0
        self.fill(new_bottle=True)

    # ------------------------------------------------------------------ bottle life
    def fill(self, new_bottle: bool = False) -> None:
        """(Re)fill the bottle, upright, at atmospheric pressure."""
        b = self.b
        jitter = b.fill_jitter_g * (2 * self.rng.random() - 1)
        self.liquid_ml = (b.fill_g + jitter) / self.rho
        self.settle = 0.0
        v_air = self._free_volume(0.0) - 0.0
        self.air = self.p_atm * max(v_air, 1.0)
        if not new_bottle:
            self.bottle_index += 1
        self._update_state(0.0)

    @property
    def liquid_g(self) -> float:
        return self.liquid_ml * self.rho

    @property
    def free_liquid_ml(self) -> float:
        return max(0.0, self.liquid_ml - self.b.residual_g / self.rho)

    # ------------------------------------------------------------------ inputs
    def command_gripper(self, t_apply: float, width: float, speed: float) -> None:
        self._pending_cmds.append((t_apply, width, speed))

    def turn(self, t0: float, duration: float, inverted: bool) -> None:
        """Start turning the bottle (the arm's move); smooth over ``duration``."""
        s1 = 1.0 if inverted else 0.0
        if duration <= 0:
            self.orient = s1
            self._turn = None
        else:
            self._turn = (t0, t0 + duration, self.orient, s1)

    def tare_pan(self) -> None:
        """The scale's zero is its own business; the pan keeps its mass."""

    # ------------------------------------------------------------------ geometry
    @property
    def opening(self) -> float:
        return self.gripper.width if self.external_width is None else self.external_width

    @property
    def held(self) -> bool:
        """The bottle is in the fingers (a loose grasp or tighter)."""
        return self.opening <= self.b.diameter_mm + 3.0

    def squeeze_depth(self) -> float:
        w = self.gripper.width if self.external_width is None else self.external_width
        d = self.b.diameter_mm - w
        return d if d > 0.0 else 0.0

    def squeeze_volume(self, d: float) -> float:
        if d <= 0.0:
            return 0.0
        x = d / self.b.diameter_mm + self._sq_d0
        return self._sq_c * (x**self._sq_p - self._sq_base)

    def _free_volume(self, v_sq: float) -> float:
        """Bottle volume at atmospheric pressure inside, minus the liquid (mL)."""
        return self.b.volume_ml - v_sq - self.hand_ml - self.liquid_ml

    def head_pa(self) -> float:
        """Hydrostatic head of the liquid column over the cap (Pa)."""
        s = self.orient
        if s <= 0.5:
            return 0.0
        h_m = self.free_liquid_ml * 1000.0 / self.area_mm2 / 1000.0
        return self.rho * 1000.0 * G * h_m * self.settle * (2.0 * s - 1.0)

    def _solve_pressure(self, v_free: float) -> float:
        a = self._a
        amount = self.air
        if a <= 0.0:
            return amount / max(v_free, 1e-3)
        bq = v_free - a * self.p_atm
        disc = math.sqrt(bq * bq + 4.0 * a * amount)
        if bq <= 0.0:
            return (disc - bq) / (2.0 * a)
        return 2.0 * amount / (bq + disc)

    # ------------------------------------------------------------------ integration
    def advance_to(self, t: float) -> None:
        """Step on a fixed grid until the world is at or just past ``t``.

        The grid is ``dt_max`` while anything moves and ``dt_quiet`` when
        nothing does (bottle at rest, no flow, gripper still), so an arm move
        or a settling wait costs few steps.  Between two grid points the
        sensor pressure is interpolated (:meth:`pressure_at`).
        """
        while self.t < t:
            self._step(self.dt_max if not self._quiet else self.dt_quiet)

    def pressure_at(self, t: float) -> float:
        """Pressure at the sensor at a recent time ``t`` (linear between grid points).

        The last few grid points are kept so that a sensor can be sampled at
        its measurement time although its reading is delivered (and the
        world advanced) a latency later.
        """
        hist = self._p_hist
        if t >= self.t or not hist:
            return self.p_open
        t1, p1 = self.t, self.p_open
        for t0, p0 in reversed(hist):
            if t0 <= t:
                return p0 + (p1 - p0) * ((t - t0) / (t1 - t0)) if t1 > t0 else p1
            t1, p1 = t0, p0
        return hist[0][1]

    def _step(self, dt: float) -> None:
        t = self.t + dt
        self._p_hist.append((self.t, self.p_open))
        moving = False

        # Gripper: commands take effect after their latency, then the position loop moves.
        cmds = self._pending_cmds
        g = self.gripper
        while cmds and cmds[0][0] <= t:
            _, w, v = cmds.popleft()
            g.target = w
            g.speed = v
        if g.width != g.target:
            g.step(dt)
            moving = True

        # Orientation (the arm turning the bottle)
        if self._turn is not None:
            t0, t1, s0, s1 = self._turn
            self.orient = s0 + (s1 - s0) * smoothstep((t - t0) / (t1 - t0))
            if t >= t1:
                self.orient = s1
                self._turn = None
            moving = True
        inverted = self.orient > 0.5
        free = self.liquid_ml - self._residual_ml
        if free < 0.0:
            free = 0.0
        target = 1.0 if (inverted and free > 0.5) else 0.0
        if self.settle != target:
            k = dt / self._settle_tau
            self.settle += (target - self.settle) * (k if k < 1.0 else 1.0)
            if abs(self.settle - target) < 1e-4:
                self.settle = target
            else:
                moving = True

        # Disturbances: flow resistance (OU on the log-conductance), weather.
        if self._res_sigma > 0.0:
            th = dt * self._res_inv_tau
            self._log_g += -self._log_g * th + self._res_sigma * math.sqrt(2.0 * th) * self.rng.normal()
        if self._atm_drift > 0.0 and t >= self._atm_next:
            # Weather: an OU process with a 10 min time constant, updated every second.
            th = (t - self._atm_t) / 600.0
            self._atm_t, self._atm_next = t, t + 1.0
            self._atm_x += -self._atm_x * th + math.sqrt(2.0 * th) * self.rng.normal()
            self.p_atm = self.p_atm0 + self._atm_drift * self._atm_x

        # Pressure from the state: squeeze -> free volume -> gas law with compliant walls.
        self._update_pressure(free)

        # Move liquid and air for dt.
        q = self.flow_ml_s
        p = self.p_air
        dist = self._dist
        if self.sealed:
            if q > 0.0:
                moving = True
                if self._bubble_rate > 0.0 and self.rng.random() < self._bubble_rate * dt:
                    self.bubble_until = self.t + dist.bubble_duration_s * (0.5 + self.rng.random())
                    self.bubbles += 1
                if self.t < self.bubble_until:
                    # An air pocket at the opening: air leaves instead of liquid for a moment.
                    air_ml = q * dist.bubble_gain * dt
                    half = 0.5 * self.v_air if self.v_air > 0.0 else 0.0
                    self.air -= p * (air_ml if air_ml < half else half)
                    q *= 0.3
                    self.flow_ml_s = q
                out = q * dt
                if out > free:
                    out = free
                self.liquid_ml -= out
                grams = out * self.rho
                self.dispensed_g += grams
                self.falling.append((t + self.fall_s, grams))
            dp = self.p_open - self.p_atm
            if dp < -self._ingress:
                # Under-pressure at the opening sucks air in (gurgling).
                d_air = (-self._ingress - dp) * (self.v_air + self._a * p) * min(1.0, dt / 0.05)
                self.air += d_air
                self.ingress_ml += d_air / max(p, 1.0)
                moving = True
        else:
            # Open to the air: the headspace equalises with the atmosphere.
            # (The amount that puts the pressure exactly at the atmosphere is p_atm times
            # the free volume at zero gauge pressure.)
            k = dt / self._eq_tau
            self.air += (self.p_atm * self.v_free - self.air) * (k if k < 1.0 else 1.0)
            if abs(self.p_air - self.p_atm) > 0.5:
                moving = True

        # Fall onto the scale pan; the stream's momentum presses on it.
        fall = self.falling
        landed = 0.0
        while fall and fall[0][0] <= t:
            landed += fall.popleft()[1]
        if landed or fall:
            moving = True
        self.pan_g += landed
        self.impact_g = (landed / dt) * self._impact_k
        self.t = t
        self._quiet = not moving

    def _update_pressure(self, free: float) -> None:
        d = self.squeeze_depth()
        v_sq = self.squeeze_volume(d) if d > 0.0 else 0.0
        v_free = self.b.volume_ml - v_sq - self.hand_ml - self.liquid_ml
        p = self._solve_pressure(v_free)
        self.v_free = v_free
        self.p_air = p
        self.v_air = v_free + self._a * (p - self.p_atm)
        inverted = self.orient > 0.5
        if inverted:
            head = self._head_k * free * self.settle * (2.0 * self.orient - 1.0)
        else:
            head = 0.0
        self.p_open = p + head
        sealed = inverted and self.settle > 0.5 and free > 0.5
        self.sealed = sealed
        q = 0.0
        if sealed:
            q = self.flow_law(self.p_open - self.p_atm)
            if q > 0.0:
                q *= math.exp(self._log_g)
        self.flow_ml_s = q

    def _update_state(self, dt: float) -> None:
        """Recompute the derived state (pressure, flow) without moving time."""
        self._update_pressure(self.free_liquid_ml)

    # ------------------------------------------------------------------ outputs
    @property
    def sensor_pa(self) -> float:
        """True absolute pressure at the sensor, near the opening."""
        return self.p_open

    def stream_flow_g_s(self) -> float:
        return self.flow_ml_s * self.rho

    def contact(self) -> tuple[float, float, float]:
        """Normal force on one fingertip (N), shear along the bottle axis (N), contact width (mm)."""
        d = self.squeeze_depth()
        if d <= 0.0:
            return 0.0, 0.0, 0.0
        b = self.b
        contact_w = min(12.0, math.pi * d / 2.0 + 2.0)
        area_m2 = contact_w * 12.0 * 1e-6
        normal = b.wall_stiffness_n_mm * d + max(0.0, self.p_air - self.p_atm) * area_m2 + 0.3
        weight_n = (b.empty_mass_g + self.liquid_g) / 1000.0 * G
        # Friction carries the weight, half per finger, along the bottle's axis.
        axis = 1.0 - 2.0 * self.orient     # +1 upright, -1 inverted
        shear = 0.5 * weight_n * axis
        return normal, shear, contact_w
