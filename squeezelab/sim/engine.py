"""The simulator's engine: the bottle world plus a schedule of device events.

Every simulated device is an *event source*: it says when its next event is
(a pressure notification arriving, a scale reading, a camera exposure) and
handles it.  The engine processes events strictly in time order, advancing the
physics to each event's time first.

How the engine is driven depends on the clock, not on the devices:

* under the :class:`~squeezelab.clock.VirtualClock` it is an *advance hook*:
  just before simulated time jumps to the next deadline, the engine handles
  every event up to it -- so the simulator advances exactly to the next
  deadline and no asyncio task wakes for a sensor sample;
* under the :class:`~squeezelab.clock.RealtimeClock` (``--realtime``, or a mix
  of real and simulated devices) :meth:`SimEngine.run` is a task that sleeps
  until each next event.

Device methods that change the world (a gripper command, an arm move) first
call :meth:`SimEngine.sync` so that the world is at "now".
"""

from __future__ import annotations

import heapq
import itertools
import math
from typing import Callable, Protocol

import numpy as np

from squeezelab.clock import Clock, VirtualClock
from squeezelab.config import Config
from squeezelab.sim.physics import BottleWorld
from squeezelab.sim.randoms import Randoms


class EventSource(Protocol):
    def first_event(self, t: float) -> float | None: ...

    def on_event(self, t: float) -> float | None:
        """Handle the event due at ``t``; return the time of the next one (or None)."""


class SimEngine:
    def __init__(self, cfg: Config, clock: Clock, seed: int) -> None:
        self.cfg = cfg
        self.clock = clock
        self.seed = seed
        # Independent, reproducible random streams: one for the world, one per device.
        self._seeds = np.random.SeedSequence(seed)
        self.world = BottleWorld(cfg.sim, Randoms(self.rng("world")), t0=clock.now())
        self._heap: list[tuple[float, int, EventSource]] = []
        self._seq = itertools.count()
        self._sources: list[EventSource] = []
        self.events = 0
        #: Opening of a real gripper (mixed rigs): the world reads it instead of its own gripper model.
        self.width_source: Callable[[], float | None] | None = None
        self._hooked = False

    def rng(self, name: str) -> np.random.Generator:
        """A random generator for ``name``, independent of the others and fixed by the seed."""
        key = sum(ord(c) * 131**i for i, c in enumerate(name)) % (2**32)
        return np.random.default_rng(np.random.SeedSequence([self.seed, key]))

    def randoms(self, name: str) -> Randoms:
        return Randoms(self.rng(name))

    def add(self, source: EventSource) -> None:
        self._sources.append(source)
        t = source.first_event(self.clock.now())
        if t is not None:
            heapq.heappush(self._heap, (t, next(self._seq), source))

    def attach(self) -> None:
        """Under the virtual clock, run as the clock's advance hook (once)."""
        if isinstance(self.clock, VirtualClock) and not self._hooked:
            self.clock.add_advance_hook(self.advance)
            self._hooked = True

    def next_event_time(self) -> float:
        return self._heap[0][0] if self._heap else math.inf

    def advance(self, t: float) -> None:
        """Handle every event due at or before ``t``, in order."""
        heap = self._heap
        world = self.world
        ws = self.width_source
        while heap and heap[0][0] <= t:
            te, _, src = heapq.heappop(heap)
            if ws is not None:
                world.external_width = ws()
            world.advance_to(te)
            nxt = src.on_event(te)
            self.events += 1
            if nxt is not None:
                heapq.heappush(heap, (nxt if nxt > te else te + 1e-6, next(self._seq), src))

    def sync(self) -> float:
        """Bring the simulation to the clock's present; return it."""
        now = self.clock.now()
        self.advance(now)
        self.world.advance_to(now)
        return now

    async def run(self) -> None:
        """Real-time driver: sleep until each next event (a no-op under the virtual clock)."""
        if self._hooked:
            return
        while True:
            nxt = self.next_event_time()
            if math.isinf(nxt):
                nxt = self.clock.now() + 0.05
            await self.clock.sleep_until(nxt)
            self.advance(self.clock.now())
