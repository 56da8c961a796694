"""Simulated twins of the rig's devices, each behind the same interface as its real driver.

(Over 400 lines on purpose: one small twin per kind of device, side by side, so that their
shared timing model reads in one place.)

Each twin models its device's timing and noise (rates, latencies, resolution,
drops) on top of :class:`~squeezelab.sim.physics.BottleWorld`, and is an event
source of the :class:`~squeezelab.sim.engine.SimEngine`.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Callable, Sequence

import numpy as np

from squeezelab.clock import Clock
from squeezelab.config import Config
from squeezelab.devices import (
    Arm, Camera, DeviceError, Gripper, PressureSensor, Sample, Scale, ScaleReading, Stream, Tactile, Trigger,
)
from squeezelab.episodes import TACTILE_SHAPE, TAXELS
from squeezelab.sim.engine import SimEngine
from squeezelab.sim.render import Snapshot, WristCameraRenderer

_CHANNELS = TACTILE_SHAPE[0] * TACTILE_SHAPE[1]     # 12 force components of the fingertip


class LazyStream(Stream):
    """A stream whose values are computed only when read (the camera's image,
    the fingertip's forces): the event just records a cheap snapshot."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self._make: Callable[[], object] | None = None
        self._pending_t = 0.0

    def publish_lazy(self, make: Callable[[], object], t: float) -> None:
        self._make = make
        self._pending_t = t
        self._rate_times.append(t)

    def latest(self) -> Sample | None:
        if self._make is not None:
            make, self._make = self._make, None
            s = Sample(make(), self._pending_t, self._seq)
            self._seq += 1
            self._latest = s
        return self._latest


class _Delayed:
    """Measurements that arrive after a latency, in order."""

    def __init__(self) -> None:
        self.q: deque[tuple[float, object]] = deque()

    def push(self, t_arrive: float, value: object) -> None:
        if self.q and t_arrive < self.q[-1][0]:
            t_arrive = self.q[-1][0]      # a link delivers in order
        self.q.append((t_arrive, value))

    def due(self, t: float) -> list[object]:
        out = []
        while self.q and self.q[0][0] <= t:
            out.append(self.q.popleft()[1])
        return out

    def next_time(self) -> float:
        return self.q[0][0] if self.q else math.inf


# ---------------------------------------------------------------------------


class SimPressure(PressureSensor):
    """MS5803-14BA on the nRF52840: samples at ~50 Hz, 0.1 mbar steps, BLE latency, rare drops."""

    driver = "sim"

    def __init__(self, cfg: Config, clock: Clock, engine: SimEngine) -> None:
        super().__init__(clock, cfg.rig.pressure.stale_after_s)
        self.c = cfg.sim.devices.pressure
        self.engine = engine
        self.rng = engine.randoms("pressure")
        self._measure_t = math.inf
        self._arrive_t = -math.inf
        engine.add(self)

    @property
    def where(self) -> str:
        return "simulated bottle"

    def first_event(self, t: float) -> float:
        self._measure_t = t + self.rng.uniform(0, 1 / self.c.rate_hz)
        return self._schedule()

    def _schedule(self) -> float:
        """The next notification: measured at ``_measure_t``, arriving a latency later (in order)."""
        c = self.c
        lat = max(0.001, c.latency_s + c.latency_jitter_s * self.rng.normal())
        self._arrive_t = max(self._measure_t + lat, self._arrive_t + 1e-4)
        return self._arrive_t

    def on_event(self, t: float) -> float:
        c = self.c
        if self.rng.random() >= c.drop_prob:
            p = self.engine.world.pressure_at(self._measure_t) + c.offset_pa \
                + c.noise_pa * self.rng.normal()
            if c.quantum_pa > 0:
                p = round(p / c.quantum_pa) * c.quantum_pa
            self.pressure.publish(p, t)
        self._measure_t += 1.0 / c.rate_hz * (1.0 + c.rate_jitter * self.rng.uniform(-1, 1))
        return self._schedule()


class SimScale(Scale):
    """Kern PCB: 3-4 readings a second, 0.1 g steps, a settling filter, unstable flag while changing."""

    driver = "sim"

    def __init__(self, cfg: Config, clock: Clock, engine: SimEngine) -> None:
        super().__init__(clock, cfg.rig.scale.stale_after_s)
        self.c = cfg.sim.devices.scale
        self.engine = engine
        self.rng = engine.randoms("scale")
        self._filtered = 0.0
        self._last_t: float | None = None
        self._last_shown = 0.0
        self._zero = 0.0
        self._out = _Delayed()
        self._next = math.inf
        engine.add(self)

    @property
    def where(self) -> str:
        return "simulated scale"

    def _true(self) -> float:
        w = self.engine.world
        return w.pan_g + w.impact_g

    def first_event(self, t: float) -> float:
        self._filtered = self._true()
        self._last_t = t
        self._next = t + self.rng.uniform(0, 1 / self.c.rate_max_hz)
        return self._next

    def on_event(self, t: float) -> float:
        c = self.c
        if t >= self._next:
            dt = t - (self._last_t if self._last_t is not None else t)
            self._last_t = t
            k = 1.0 - math.exp(-dt / c.settle_tau_s) if dt > 0 else 0.0
            self._filtered += (self._true() - self._filtered) * k
            shown = self._filtered - self._zero + c.noise_g * self.rng.normal()
            shown = round(shown / c.quantum_g) * c.quantum_g
            rate = abs(shown - self._last_shown) / dt if dt > 0 else 0.0
            self._last_shown = shown
            self._out.push(t + c.latency_s, ScaleReading(round(shown, 4), rate < c.unstable_rate_g_s))
            self._next = t + 1.0 / self.rng.uniform(c.rate_min_hz, c.rate_max_hz)
        for r in self._out.due(t):
            self.weight.publish(r, t)
        return min(self._next, self._out.next_time())

    async def tare(self) -> None:
        self.engine.sync()
        self._zero = self._filtered
        n = self.weight.count
        await self.clock.wait_until(lambda: self.weight.count > n + 1, timeout=3.0)


class SimTactile(Tactile):
    """The 2x2 magnetic fingertip: forces from the contact and the pressure inside, with noise and drift."""

    driver = "sim"
    # Taxel centres (mm) on the pad, in the driver's order; y runs along the bottle's axis.
    TAXEL_XY = np.array([[-3.0, -3.0], [3.0, -3.0], [-3.0, 3.0], [3.0, 3.0]], np.float32)

    def __init__(self, cfg: Config, clock: Clock, engine: SimEngine) -> None:
        super().__init__(clock, cfg.rig.tactile.stale_after_s)
        self.c = cfg.sim.devices.tactile
        self.engine = engine
        self.rng = engine.rng("tactile")
        self.forces = LazyStream("tactile")
        self._drift = [0.0] * _CHANNELS
        self._drift_t = clock.now()
        self._held = False
        self.new_grasp()
        self._next = math.inf
        engine.add(self)

    @property
    def where(self) -> str:
        return "simulated fingertip"

    def streams(self) -> Sequence[Stream]:
        return (self.forces,)

    def new_grasp(self) -> None:
        """Each grasp lands the bottle a little differently on the pad."""
        self._centre = self.rng.uniform(-1.5, 1.5, 2).astype(np.float32)
        self._d2 = ((self.TAXEL_XY - self._centre) ** 2).sum(axis=1).tolist()
        self._side = np.sign(self.TAXEL_XY[:, 0] - self._centre[0]).tolist()

    def first_event(self, t: float) -> float:
        self._next = t + self.rng.uniform(0, 1 / self.c.rate_hz)
        return self._next

    def on_event(self, t: float) -> float:
        w = self.engine.world
        held = w.held
        if held and not self._held:
            self.new_grasp()
        self._held = held
        normal, shear, contact_w = w.contact()
        self.forces.publish_lazy(lambda: self._forces(t, normal, shear, contact_w), t + self.c.latency_s)
        self._next = t + 1.0 / self.c.rate_hz
        return self._next

    def _forces(self, t: float, normal: float, shear: float, contact_w: float) -> np.ndarray:
        """TACTILE_SHAPE (4, 3) forces in N: the contact spread over the taxels, plus drift and noise, clamped.

        Plain float arithmetic on the 12 components (numpy's per-call cost would dominate)."""
        c = self.c
        dt = t - self._drift_t
        self._drift_t = t
        z = self.rng.standard_normal(2 * _CHANNELS).tolist()
        drift = self._drift
        if c.drift_n_sqrt_s > 0 and dt > 0:
            k = c.drift_n_sqrt_s * math.sqrt(dt)
            for i in range(_CHANNELS):
                drift[i] += k * z[i]
        noise = c.noise_n
        out = [drift[i] + noise * z[_CHANNELS + i] for i in range(_CHANNELS)]
        if normal > 0:
            spread = 2.5 + 0.25 * contact_w
            inv = -0.5 / (spread * spread)
            wts = [math.exp(d * inv) for d in self._d2]
            total = sum(wts)
            for i in range(TAXELS):
                wi = wts[i] / total
                out[3 * i] += 0.08 * normal * wi * self._side[i]
                out[3 * i + 1] += shear * wi
                out[3 * i + 2] -= normal * wi
        for i in range(TAXELS):
            for j, (lo, hi) in enumerate(((-5.0, 5.0), (-5.0, 5.0), (-10.0, 0.0))):
                v = out[3 * i + j]
                out[3 * i + j] = lo if v < lo else (hi if v > hi else v)
        return np.array(out, dtype=np.float32).reshape(TACTILE_SHAPE)


class SimCamera(Camera):
    """The wrist camera: exposure times at its frame rate, the image rendered when read."""

    driver = "sim"

    def __init__(self, cfg: Config, clock: Clock, engine: SimEngine) -> None:
        rc = cfg.rig.camera
        super().__init__(clock, rc.height, rc.width, rc.stale_after_s)
        self.c = cfg.sim.devices.camera
        self.fps = rc.fps
        self.engine = engine
        b = cfg.sim.bottle
        self.renderer = WristCameraRenderer(rc.height, rc.width, b.diameter_mm, engine.rng("camera"),
                                            self.c.noise, self.c.brightness_jitter, b.orifice.diameter_mm)
        self.frames = LazyStream("camera")
        self._next = math.inf
        self.rendered = 0
        engine.add(self)

    @property
    def where(self) -> str:
        return f"simulated {self.width}x{self.height}"

    def streams(self) -> Sequence[Stream]:
        return (self.frames,)

    def first_event(self, t: float) -> float:
        self._next = t + 1.0 / self.fps
        return self._next

    def on_event(self, t: float) -> float:
        w = self.engine.world
        snap = Snapshot(
            t=t, width_mm=w.gripper.width if w.external_width is None else w.external_width,
            squeeze_mm=w.squeeze_depth(), orient=w.orient, fill=w.liquid_ml / w.b.volume_ml,
            flow_g_s=w.stream_flow_g_s(), jet_speed=math.sqrt(max(0.0, 2 * (w.p_open - w.p_atm) / 1000.0)),
            pan_g=w.pan_g, held=w.held, bubble=w.t < w.bubble_until,
        )
        self.frames.publish_lazy(lambda: self._render(snap), t + self.c.latency_s)
        self._next = t + 1.0 / self.fps
        return self._next

    def _render(self, snap: Snapshot) -> np.ndarray:
        self.rendered += 1
        return self.renderer.render(snap)


class SimGripper(Gripper):
    """Schunk EGK 40 twin: position resolution, speed limit, command latency, status at 20 Hz."""

    driver = "sim"

    def __init__(self, cfg: Config, clock: Clock, engine: SimEngine) -> None:
        super().__init__(clock, cfg.rig.gripper.stale_after_s)
        self.c = cfg.sim.devices.gripper
        self.engine = engine
        self.rng = engine.randoms("gripper")
        self.min_width = self.c.min_width_mm
        self.max_width = self.c.max_width_mm
        self._next = math.inf
        self.commands = 0
        engine.add(self)

    @property
    def where(self) -> str:
        return "simulated gripper"

    def first_event(self, t: float) -> float:
        self._publish(t)
        self._next = t + 1.0 / self.c.rate_hz
        return self._next

    def _publish(self, t: float) -> None:
        w = self.engine.world.gripper.width
        res = self.c.resolution_mm
        self.width.publish(round(w / res) * res, t)

    def on_event(self, t: float) -> float:
        self._publish(t)
        self._next = t + 1.0 / self.c.rate_hz
        return self._next

    async def command(self, width_mm: float, speed_mm_s: float) -> None:
        if not (math.isfinite(width_mm) and math.isfinite(speed_mm_s)):
            raise DeviceError(f"non-finite gripper command ({width_mm}, {speed_mm_s})")
        now = self.engine.sync()
        w = min(max(width_mm, self.min_width), self.max_width)
        v = min(max(speed_mm_s, 0.01), self.c.max_speed_mm_s)
        self.engine.world.command_gripper(now + self.c.latency_s, w, v)
        self.commands += 1

    async def stop(self) -> None:
        now = self.engine.sync()
        g = self.engine.world.gripper
        self.engine.world.command_gripper(now + self.c.latency_s, g.width, g.speed)


class SimArm(Arm):
    """UR3 twin: named poses with realistic durations; turning inverts the simulated bottle."""

    driver = "sim"
    INVERTED = {"inverted"}
    KNOWN = ("holder", "grasp", "above_scale", "inverted", "upright")

    def __init__(self, cfg: Config, clock: Clock, engine: SimEngine) -> None:
        super().__init__(clock)
        self.c = cfg.sim.devices.arm
        self.engine = engine
        self.rng = engine.randoms("arm")
        self.pose = "holder"
        self._tcp = [0.3, -0.2, 0.25, 0.0, math.pi, 0.0]

    @property
    def where(self) -> str:
        return "simulated UR3"

    def _duration(self, src: str, dst: str) -> float:
        c = self.c
        if (src in self.INVERTED) != (dst in self.INVERTED):
            base = c.turn_s
        elif dst in ("holder", "grasp") or src in ("holder", "grasp"):
            base = c.place_s if dst == "holder" else (c.grasp_s if dst == "grasp" else c.lift_s)
        else:
            base = c.lift_s
        return base * (1.0 + c.jitter * self.rng.uniform(-1, 1))

    async def move(self, pose: str, progress: Callable[[float], None] | None = None) -> None:
        if pose not in self.KNOWN:
            raise DeviceError(f"unknown arm pose {pose!r} (known: {', '.join(self.KNOWN)})")
        if pose == self.pose:
            return
        now = self.engine.sync()
        dur = self._duration(self.pose, pose)
        turning = (self.pose in self.INVERTED) != (pose in self.INVERTED)
        if turning:
            self.engine.world.turn(now, dur, inverted=pose in self.INVERTED)
        end = now + dur
        steps = max(1, int(dur / 0.25))
        for i in range(1, steps + 1):
            await self.clock.sleep_until(now + dur * i / steps)
            if progress is not None:
                progress(i / steps)
        await self.clock.sleep_until(end)
        self.pose = pose

    async def stop(self) -> None:
        return None

    def tcp_pose(self) -> Sequence[float]:
        return list(self._tcp)


class SimTrigger(Trigger):
    """The Gello trigger twin, read ``rate_hz`` times a second.  Who squeezes it is its
    ``source`` (time -> 0..1): nobody here (driver ``sim``: it stays released); the
    operator model (``sim-operator``, :class:`squeezelab.sim.operator.OperatorTrigger`)
    or a person at the keyboard (``keyboard``, :class:`squeezelab.sim.keyboard.KeyboardTrigger`)."""

    driver = "sim"

    def __init__(self, cfg: Config, clock: Clock, engine: SimEngine) -> None:
        rc = cfg.rig.trigger
        super().__init__(clock, rc.stale_after_s)
        self.engine = engine
        self.rate_hz = rc.rate_hz
        self.source: Callable[[float], float] | None = None
        self.rest = 0.0
        self._next = math.inf
        engine.add(self)

    @property
    def where(self) -> str:
        return "simulated trigger"

    def first_event(self, t: float) -> float:
        self._next = t + 1.0 / self.rate_hz
        return self._next

    def on_event(self, t: float) -> float:
        v = self.rest if self.source is None else float(self.source(t))
        self.value.publish(min(1.0, max(0.0, v)), t)
        self._next = t + 1.0 / self.rate_hz
        return self._next
