"""The rig: one device of each kind, built from the config's driver names.

Which device serves each kind is the driver registry's business
(:mod:`squeezelab.registry`): the config names a driver per kind
(``rig.<kind>.driver``), the registry knows its device class and builds it
(:meth:`~squeezelab.registry.DriverSpec.build`).  A driver's SDK is imported
only when that driver is built; a missing extra becomes a one-line hint
(:class:`~squeezelab.devices.MissingExtra`).  The simulator
(:class:`~squeezelab.sim.engine.SimEngine`) is created when any device built is
simulated -- the twins, the operator model on the trigger, the simulated
people's hand -- and handed to each simulated device's constructor.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field, fields
from typing import Any, Iterable

from squeezelab.clock import Clock
from squeezelab.config import Config
from squeezelab.devices import (
    Arm, Camera, Device, DeviceError, Gripper, Hand, PressureSensor, Scale, Tactile, Trigger,
)
from squeezelab.registry import KINDS

log = logging.getLogger(__name__)


@dataclass
class Rig:
    """The devices of one run, and the simulator behind the simulated ones."""

    cfg: Config
    clock: Clock
    pressure: PressureSensor
    # None only in a rig built for a protocol that does not need them (``build_rig(kinds=...)``).
    scale: Scale | None = None
    tactile: Tactile | None = None
    gripper: Gripper | None = None
    arm: Arm | None = None
    camera: Camera | None = None
    trigger: Trigger | None = None
    hand: Hand | None = None
    engine: Any = None          # SimEngine when any device is simulated
    assistant: Any = None       # who refills bottles (squeezelab.assistant)
    tasks: list[asyncio.Task] = field(default_factory=list)

    @property
    def sim(self) -> bool:
        """Every device of this rig is simulated."""
        return self.cfg.rig.simulated(self.devices())

    def devices(self) -> dict[str, Device]:
        out: dict[str, Device] = {}
        for k in KINDS:
            d = getattr(self, k)
            if d is not None:
                out[k] = d
        return out

    async def connect(self, timeout: float = 30.0) -> None:
        """Connect every device in parallel; one clear error names the first that failed."""
        devs = self.devices()

        async def one(kind: str, dev: Device) -> None:
            try:
                await asyncio.wait_for(dev.connect(), timeout)
            except asyncio.TimeoutError:
                raise DeviceError(f"{kind} ({dev.driver}, {dev.where}): no answer within {timeout:.0f} s") from None
            except DeviceError as e:
                raise DeviceError(f"{kind} ({dev.driver}, {dev.where}): {e}", e.hint) from None

        results = await asyncio.gather(*(one(k, d) for k, d in devs.items()), return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        if errors:
            await self.close()
            raise errors[0]

    def start(self) -> None:
        """Start each device's background task, and the simulator's driver."""
        if self.engine is not None:
            self.engine.attach()
            self.tasks.append(self.clock.spawn(self.engine.run(), name="sim-engine"))
        for kind, dev in self.devices().items():
            self.tasks.append(self.clock.spawn(dev.run(), name=f"device-{kind}"))

    async def close(self) -> None:
        for t in self.tasks:
            t.cancel()
        for t in self.tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception) as e:  # noqa: BLE001
                if not isinstance(e, asyncio.CancelledError):
                    log.warning("device task %s ended with %r", t.get_name(), e)
        self.tasks.clear()
        for kind, dev in self.devices().items():
            try:
                await dev.disconnect()
            except Exception as e:  # noqa: BLE001 - closing must reach every device
                log.warning("disconnecting the %s failed: %s", kind, e)


#: What the robot protocol needs; the camera and the trigger come when configured (and asked for).
ROBOT_KINDS = ("pressure", "scale", "tactile", "gripper", "arm")
#: What the robot rig builds by default: every kind but those asked for by name.
_ON_REQUEST = ("trigger", "hand")

assert set(KINDS) <= {f.name for f in fields(Rig)}, "Rig needs a field for every kind of device"


def rig_kinds(cfg: Config, *, trigger: bool = False, kinds: Iterable[str] | None = None) -> tuple[str, ...]:
    """The kinds :func:`build_rig` builds for these arguments (in :data:`KINDS` order), drivers
    ``none`` left out."""
    if kinds is None:
        wanted = {k for k in KINDS if k not in _ON_REQUEST or (k == "trigger" and trigger)}
    else:
        wanted = set(kinds)
        unknown = wanted - set(KINDS)
        if unknown:
            raise DeviceError(f"no device kind {', '.join(sorted(unknown))} (known: {', '.join(KINDS)})")
        if "pressure" not in wanted:
            raise DeviceError("every rig needs the pressure sensor (the instrumented bottle)")
    specs = cfg.rig.specs()
    return tuple(k for k in KINDS if k in wanted and specs[k].used)


def build_rig(cfg: Config, clock: Clock, seed: int | None = None, *, trigger: bool = False,
              kinds: Iterable[str] | None = None) -> Rig:
    """Build (not connect) the rig the config describes.

    ``kinds`` builds only those devices, for a protocol that needs other ones
    (the manual trials: ``("pressure", "hand")``); each one named must be
    configured.  ``None`` builds the robot rig: every configured device, the
    trigger only when ``trigger`` is true (then it must be configured), no hand.
    """
    if kinds is None:
        required = ROBOT_KINDS + (("trigger",) if trigger else ())
    else:
        required = tuple(k for k in KINDS if k in set(kinds))
    built = rig_kinds(cfg, trigger=trigger, kinds=kinds)
    specs = cfg.rig.specs(built)
    for kind in required:
        if kind not in built:
            raise DeviceError(f"the rig needs a {kind}, but rig.{kind}.driver = 'none'")
    # An unset address is a message here, never a connection attempt.
    cfg.require_settings(k for k, s in specs.items() if s.real)
    engine = None
    if any(s.simulated for s in specs.values()):
        from squeezelab.sim.engine import SimEngine

        engine = SimEngine(cfg, clock, cfg.seed if seed is None else seed)
    made: dict[str, Device] = {kind: s.build(cfg, clock, engine) for kind, s in specs.items()}
    from squeezelab.assistant import ConsoleAssistant, SimAssistant

    # "auto": the simulator refills a simulated bottle; a real one needs a person.
    if cfg.rig.refill == "auto" and specs["pressure"].simulated:
        assistant = SimAssistant(engine)
    else:
        # The fake lab (squeezelab sim fake-lab) answers the refill prompt with its simulated technician.
        from squeezelab.sim.fakelab import active_lab

        lab = active_lab()
        assistant = ConsoleAssistant() if lab is None else ConsoleAssistant(ask=lab.answer_refill)
    rig = Rig(cfg=cfg, clock=clock, engine=engine, assistant=assistant, **made)  # type: ignore[arg-type]
    if engine is not None and "gripper" in specs and not specs["gripper"].simulated:
        g = rig.gripper

        def width() -> float | None:
            s = g.width.latest()
            return None if s is None else s.value

        engine.width_source = width
    return rig
