"""Device interfaces: one small async interface per kind of device.

Every real driver (``squeezelab.drivers``) and its simulated twin
(``squeezelab.sim.devices``) implement the interface of its kind, and the rig
config picks which.  The protocol, the agents and the control loop only ever
see these interfaces -- never "is this the simulator?".

Sensors publish into a :class:`Stream`: a latest-value mailbox with the
arrival time of every sample (measured on the rig's :class:`~squeezelab.clock.Clock`),
an optional history that the recorder drains, a rate estimate and counters for
dropped input.  Staleness is judged from a sample's age against the device's
``stale_after``.

Lifecycle of every device::

    await dev.connect()      # open ports/links; raise DeviceError with a hint on failure
    task = clock.spawn(dev.run())   # background work: reading, keep-alive, simulation
    ...
    await dev.disconnect()   # also called after errors; must be safe to call twice
"""

from __future__ import annotations

import math
import threading
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass
from typing import Callable, ClassVar, Generic, NamedTuple, Sequence, TypeVar

import numpy as np

from squeezelab.clock import Clock

T = TypeVar("T")


class DeviceError(RuntimeError):
    """A device failed; ``hint`` is a one-line suggestion for the operator."""

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.hint = hint


class MissingExtra(DeviceError):
    """A driver needs an optional dependency that is not installed."""

    def __init__(self, driver: str, module: str, extra: str) -> None:
        super().__init__(
            f"driver {driver!r} needs the Python module {module!r}",
            hint=f"pip install 'squeezelab[{extra}]'",
        )
        self.extra = extra


class Sample(NamedTuple, Generic[T]):
    """One sample of a stream (a tuple: cheap to make, hundreds per simulated second)."""

    value: T
    t: float      # arrival time on the rig clock (what a real driver measures)
    seq: int      # 0, 1, 2, ... per stream


class Stream(Generic[T]):
    """Latest value + history of one sensor channel.

    ``publish`` may be called from a reader thread; readers on the event loop
    call ``latest``/``drain``.  A lock keeps the pair (value, time) consistent.
    """

    def __init__(self, name: str, keep_history: bool = False, history_limit: int = 1_000_000) -> None:
        self.name = name
        self._lock = threading.Lock()
        self._latest: Sample[T] | None = None
        self._seq = 0
        self.keep_history = keep_history
        self._history: deque[Sample[T]] = deque(maxlen=history_limit)
        self._rate_times: deque[float] = deque(maxlen=64)
        self.dropped = 0          # corrupt or rejected input, counted by the driver
        self.drop_reasons: dict[str, int] = {}

    def publish(self, value: T, t: float) -> Sample[T]:
        with self._lock:
            s = Sample(value, t, self._seq)
            self._seq += 1
            self._latest = s
            self._rate_times.append(t)
            if self.keep_history:
                self._history.append(s)
            return s

    def drop(self, reason: str) -> None:
        with self._lock:
            self.dropped += 1
            self.drop_reasons[reason] = self.drop_reasons.get(reason, 0) + 1

    def latest(self) -> Sample[T] | None:
        return self._latest

    def drain(self) -> list[Sample[T]]:
        """Every sample published since the previous drain (needs ``keep_history``)."""
        with self._lock:
            out = list(self._history)
            self._history.clear()
            return out

    def clear(self) -> None:
        with self._lock:
            self._history.clear()

    @property
    def count(self) -> int:
        return self._seq

    def rate_hz(self) -> float:
        """Mean arrival rate over the last samples (0 when fewer than two)."""
        with self._lock:
            ts = list(self._rate_times)
        if len(ts) < 2 or ts[-1] <= ts[0]:
            return 0.0
        return (len(ts) - 1) / (ts[-1] - ts[0])


@dataclass
class DeviceStatus:
    """What ``squeezelab devices`` and the live display show for one device."""

    kind: str
    driver: str
    where: str = ""
    connected: bool = False
    rate_hz: float = 0.0
    latency_s: float | None = None
    age_s: float | None = None
    dropped: int = 0
    detail: str = ""
    hint: str | None = None


class Device(ABC):
    """Base of every device: a name, a clock, connect/run/disconnect."""

    kind: ClassVar[str] = "device"
    driver: ClassVar[str] = "?"

    def __init__(self, clock: Clock, stale_after: float = 0.5) -> None:
        self.clock = clock
        self.stale_after = stale_after
        self.connected = False

    async def connect(self) -> None:
        self.connected = True

    async def run(self) -> None:
        """Background work for the whole run (reading, keep-alive, simulation).

        The default has nothing to do.  Cancelled at shutdown.
        """
        return None

    async def disconnect(self) -> None:
        self.connected = False

    @property
    def where(self) -> str:
        return ""

    def streams(self) -> Sequence[Stream]:
        return ()

    def status(self) -> DeviceStatus:
        streams = self.streams()
        main = streams[0] if streams else None
        age = None
        if main is not None and main.latest() is not None:
            age = self.clock.now() - main.latest().t
        return DeviceStatus(
            kind=self.kind,
            driver=self.driver,
            where=self.where,
            connected=self.connected,
            rate_hz=main.rate_hz() if main else 0.0,
            age_s=age,
            dropped=sum(s.dropped for s in streams),
        )

    def is_fresh(self, stream: Stream | None = None) -> bool:
        """True when the (main) stream has a sample younger than ``stale_after``."""
        stream = stream or (self.streams()[0] if self.streams() else None)
        if stream is None:
            return True
        s = stream.latest()
        return s is not None and (self.clock.now() - s.t) <= self.stale_after

    def health(self) -> str | None:
        """None while the device can be trusted; otherwise one line saying why not.

        Part of every device's interface: the control loop asks it, each step, of
        exactly the devices the agent and the protocol state need.  The default
        judges the connection and the age of the main stream; a driver adds what
        only it knows (a dropped link, a hung child process, a fault code)."""
        if not self.connected:
            return "not connected"
        streams = self.streams()
        if not streams:
            return None
        s = streams[0].latest()
        if s is None:
            return "no reading yet"
        age = self.clock.now() - s.t
        if age > self.stale_after:
            return f"stale ({age:.2f} s old, limit {self.stale_after:.2f} s)"
        return None

    def healthy(self) -> bool:
        return self.health() is None


# ---------------------------------------------------------------------------
# The kinds of device of the rig
# ---------------------------------------------------------------------------


class PressureSensor(Device):
    """The instrumented bottle: absolute pressure near the opening, in Pa."""

    kind = "pressure"

    def __init__(self, clock: Clock, stale_after: float = 0.25) -> None:
        super().__init__(clock, stale_after)
        self.pressure: Stream[float] = Stream("pressure", keep_history=True)
        self.temperature: Stream[float] = Stream("temperature")
        #: False while the link is down (BLE dropped); the protocol ends a trial as ``fault``.
        self.link_up = True

    def streams(self) -> Sequence[Stream]:
        return (self.pressure,)

    def health(self) -> str | None:
        if not self.link_up:
            return "link down"
        return super().health()


@dataclass(frozen=True, slots=True)
class ScaleReading:
    grams: float
    stable: bool


class Scale(Device):
    """The scale under the stream, read at its own rate (3-4 Hz), grams."""

    kind = "scale"

    def __init__(self, clock: Clock, stale_after: float = 1.5) -> None:
        super().__init__(clock, stale_after)
        self.weight: Stream[ScaleReading] = Stream("scale", keep_history=True)

    def streams(self) -> Sequence[Stream]:
        return (self.weight,)

    @abstractmethod
    async def tare(self) -> None:
        """Zero the scale; returns once readings are relative to the new zero."""


class Tactile(Device):
    """The 2x2 tactile fingertip: forces in N of shape :data:`squeezelab.episodes.TACTILE_SHAPE`
    (4 taxels x 3 axes), taxel order fixed by the driver."""

    kind = "tactile"

    def __init__(self, clock: Clock, stale_after: float = 0.25) -> None:
        super().__init__(clock, stale_after)
        self.forces: Stream[np.ndarray] = Stream("tactile")

    def streams(self) -> Sequence[Stream]:
        return (self.forces,)


class Camera(Device):
    """The wrist camera: latest RGB frame (H, W, 3) uint8 at the policy's size."""

    kind = "camera"

    def __init__(self, clock: Clock, height: int, width: int, stale_after: float = 0.25) -> None:
        super().__init__(clock, stale_after)
        self.height = height
        self.width = width
        self.frames: Stream[np.ndarray] = Stream("camera")

    def streams(self) -> Sequence[Stream]:
        return (self.frames,)


class Gripper(Device):
    """The parallel gripper, in opening width (mm, 0 = closed).

    ``command`` is non-blocking: it sends a target and returns.  Limits that
    keep the bottle and the rig safe are *not* the driver's job alone:
    :class:`squeezelab.safety.SafeGripper` wraps every gripper.
    """

    kind = "gripper"

    def __init__(self, clock: Clock, stale_after: float = 0.25) -> None:
        super().__init__(clock, stale_after)
        self.width: Stream[float] = Stream("gripper")
        self.min_width = 0.0
        self.max_width = 80.0

    def streams(self) -> Sequence[Stream]:
        return (self.width,)

    @abstractmethod
    async def command(self, width_mm: float, speed_mm_s: float) -> None:
        """Start moving to ``width_mm`` at ``speed_mm_s``; do not wait."""

    @abstractmethod
    async def stop(self) -> None:
        """Stop where it is."""

    async def move_to(self, width_mm: float, speed_mm_s: float, tol_mm: float = 0.2, timeout: float = 10.0) -> bool:
        """Command and wait (on the clock) until the width is within ``tol_mm``."""
        await self.command(width_mm, speed_mm_s)

        def reached() -> bool:
            s = self.width.latest()
            return s is not None and abs(s.value - width_mm) <= tol_mm

        return await self.clock.wait_until(reached, timeout)


class Arm(Device):
    """The robot arm: named poses from the rig config."""

    kind = "arm"

    @abstractmethod
    async def move(self, pose: str, progress: Callable[[float], None] | None = None) -> None:
        """Move to the named pose (``holder``, ``grasp``, ``above_scale``,
        ``inverted``, ``upright``); returns when there.  Raises DeviceError."""

    @abstractmethod
    async def stop(self) -> None:
        """Stop any motion."""

    def tcp_pose(self) -> Sequence[float] | None:
        return None


class Trigger(Device):
    """The teleoperation trigger: 0 = released, 1 = fully squeezed."""

    kind = "trigger"

    def __init__(self, clock: Clock, stale_after: float = 0.25) -> None:
        super().__init__(clock, stale_after)
        self.value: Stream[float] = Stream("trigger")

    def streams(self) -> Sequence[Stream]:
        return (self.value,)



@dataclass(frozen=True, slots=True)
class Instruction:
    """What a protocol asks of the person who squeezes the bottle by hand (manual trials).

    ``kind`` is one of ``person`` (a new person takes the full bottle),
    ``upright`` (stop squeezing, hold the bottle upright), ``invert`` (turn it
    upside down over the cup, not squeezed), ``squeeze`` (squeeze for
    ``duration_s``, keeping the stream constant), ``empty`` (the bottle is
    empty, put it down) and ``release`` (stop: the run is over); ``text`` is
    the same for a person to read.
    """

    kind: str
    text: str
    person: int
    trial: int = -1
    trial_in_bottle: int = 0
    duration_s: float = math.nan


class Hand(Device):
    """Whoever squeezes the bottle by hand in the manual trials: a person at the
    terminal on the real rig, simulated people on the simulated one.  It has no
    stream of its own -- the bottle's pressure is what gets recorded."""

    kind = "hand"

    @abstractmethod
    async def instruct(self, instruction: Instruction) -> None:
        """Tell the person what to do next; return once they are doing it."""
