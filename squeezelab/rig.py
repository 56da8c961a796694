"""The rig: one device of each kind, built from the config's driver names.

The registry maps ``(kind, driver)`` to a factory given as ``"module:attr"``
so that a driver's SDK is imported only when that driver is used; a missing
extra becomes a one-line hint (:class:`~squeezelab.devices.MissingExtra`).

Every factory has the same signature: ``factory(cfg, clock, engine)`` where
``engine`` is the simulator (for ``sim`` drivers) or ``None``.
"""

from __future__ import annotations

import asyncio
import importlib
import logging
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from squeezelab.clock import Clock
from squeezelab.config import Config
from squeezelab.devices import (
    Arm, Camera, Device, DeviceError, Gripper, MissingExtra, PressureSensor, Scale, Tactile, Trigger,
)

log = logging.getLogger(__name__)

#: (kind, driver) -> "module:factory", and the extra that provides its SDK.
DRIVERS: dict[tuple[str, str], tuple[str, str | None]] = {
    ("pressure", "sim"): ("squeezelab.sim.devices:SimPressure", None),
    ("scale", "sim"): ("squeezelab.sim.devices:SimScale", None),
    ("tactile", "sim"): ("squeezelab.sim.devices:SimTactile", None),
    ("camera", "sim"): ("squeezelab.sim.devices:SimCamera", None),
    ("gripper", "sim"): ("squeezelab.sim.devices:SimGripper", None),
    ("arm", "sim"): ("squeezelab.sim.devices:SimArm", None),
    ("trigger", "sim"): ("squeezelab.sim.devices:SimTrigger", None),
    ("pressure", "ble"): ("squeezelab.drivers.ble_bottle:make", None),
    ("scale", "kern"): ("squeezelab.drivers.kern_scale:make", None),
    ("tactile", "magtouch"): ("squeezelab.drivers.magtouch:make", None),
    ("camera", "realsense"): ("squeezelab.drivers.realsense:make", "realsense"),
    ("gripper", "schunk"): ("squeezelab.drivers.schunk_egk:make", "gripper"),
    ("arm", "ur3"): ("squeezelab.drivers.ur3:make", "ur"),
    ("trigger", "gello"): ("squeezelab.drivers.gello_trigger:make", "gello"),
}

KINDS = ("pressure", "scale", "tactile", "camera", "gripper", "arm", "trigger")


def _load(kind: str, driver: str) -> Callable[..., Device]:
    try:
        target, extra = DRIVERS[(kind, driver)]
    except KeyError:
        raise DeviceError(f"no driver {driver!r} for the {kind}") from None
    module, attr = target.split(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if extra is not None and e.name and not e.name.startswith("squeezelab"):
            raise MissingExtra(driver, e.name, extra) from None
        raise
    return getattr(mod, attr)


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
    engine: Any = None          # SimEngine when any device is simulated
    assistant: Any = None       # who refills bottles (squeezelab.assistant)
    tasks: list[asyncio.Task] = field(default_factory=list)

    @property
    def sim(self) -> bool:
        return self.cfg.rig.all_sim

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


def build_rig(cfg: Config, clock: Clock, seed: int | None = None, *, trigger: bool = False,
              kinds: Iterable[str] | None = None) -> Rig:
    """Build (not connect) the rig the config describes.

    ``kinds`` builds only those devices, for a protocol that needs fewer
    (the manual trials need only ``("pressure",)``); each one named must be
    configured.  ``None`` builds the robot rig: every configured device, the
    trigger only when ``trigger`` is true.
    """
    drivers = cfg.rig.drivers()
    if kinds is None:
        wanted = {k for k in KINDS if k != "trigger" or trigger}
        required: tuple[str, ...] = ROBOT_KINDS
    else:
        wanted = set(kinds)
        unknown = wanted - set(KINDS)
        if unknown:
            raise DeviceError(f"no device kind {', '.join(sorted(unknown))} (known: {', '.join(KINDS)})")
        if "pressure" not in wanted:
            raise DeviceError("every rig needs the pressure sensor (the instrumented bottle)")
        required = tuple(k for k in KINDS if k in wanted)
    # An unset address is a message here, never a connection attempt.
    cfg.require_settings(k for k in KINDS if k in wanted and drivers[k] not in ("sim", "none"))
    engine = None
    if any(drivers[k] == "sim" for k in wanted):
        from squeezelab.sim.engine import SimEngine

        engine = SimEngine(cfg, clock, cfg.seed if seed is None else seed)
    made: dict[str, Device | None] = {}
    for kind in KINDS:
        driver = drivers[kind]
        if driver == "none" or kind not in wanted:
            made[kind] = None
            continue
        factory = _load(kind, driver)
        made[kind] = factory(cfg, clock, engine if driver == "sim" else None)
    for kind in required:
        if made[kind] is None:
            raise DeviceError(f"the rig needs a {kind}")
    from squeezelab.assistant import ConsoleAssistant, SimAssistant

    # "auto": the simulator refills a simulated bottle; a real one needs a person.
    if cfg.rig.refill == "auto" and drivers["pressure"] == "sim":
        assistant = SimAssistant(engine)
    else:
        assistant = ConsoleAssistant()
    rig = Rig(cfg=cfg, clock=clock, engine=engine, assistant=assistant, **made)  # type: ignore[arg-type]
    if engine is not None and made["gripper"] is not None and drivers["gripper"] != "sim":
        g = rig.gripper

        def width() -> float | None:
            s = g.width.latest()
            return None if s is None else s.value

        engine.width_source = width
    return rig
