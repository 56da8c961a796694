"""The one clock of the rig.

Every piece of control code asks a :class:`Clock` for the time and sleeps through
it.  Two implementations are interchangeable:

* :class:`RealtimeClock` -- wall-clock time from ``time.perf_counter``.  A
  *precise* sleep (used for control deadlines) sleeps in the event loop until
  shortly before the deadline and then spins for the last stretch, because the
  event loop's own timer wakes a millisecond or more late.  Wake-up times are
  measured and deadlines that were already past are counted as overruns.

* :class:`VirtualClock` -- simulated time.  Tasks that take part in the
  simulation are started with :meth:`Clock.spawn`; when every one of them is
  parked in the clock (sleeping until some deadline), the clock jumps exactly to
  the earliest deadline and wakes that sleeper.  A 20 s trial then simulates in
  milliseconds, and the order of events is fully deterministic.

  The one rule for participants: while parked they must be waiting on the
  clock.  A participant that awaits something else (a thread, a queue) is
  simply "busy" -- simulated time stands still until it comes back -- which is
  exactly what the simulation wants (the control step takes zero simulated
  time).  Waiting for a condition that only a *later* simulated time can make
  true must go through :meth:`Clock.wait_until`, which polls on the clock.

This module is the only place in the control code that touches
``asyncio.sleep`` or the system time.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import math
import sys
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Awaitable, Callable, Coroutine, Any


@dataclass(frozen=True, slots=True)
class Tick:
    """One control tick: which deadline it was and when it actually happened."""

    index: int          # deadline number since the ticker started (gaps = skipped deadlines)
    scheduled: float    # clock time of the deadline
    actual: float       # measured clock time at wake-up
    skipped: int        # deadlines missed just before this one (overruns)

    @property
    def lateness(self) -> float:
        return self.actual - self.scheduled


class Clock(ABC):
    """Time source and sleeper shared by every task of a run."""

    #: True for wall-clock time (real hardware, or the simulator paced with ``--realtime``).
    realtime: bool = False

    def __init__(self) -> None:
        self.overruns = 0

    @abstractmethod
    def now(self) -> float:
        """Seconds on this clock (monotonic, arbitrary origin)."""

    @abstractmethod
    async def sleep_until(self, deadline: float, *, precise: bool = False) -> float:
        """Sleep until ``deadline``; return the measured wake-up time.

        ``precise`` asks the real-time clock to spin the final stretch; the
        virtual clock is always exact.
        """

    async def sleep(self, seconds: float) -> float:
        return await self.sleep_until(self.now() + max(0.0, seconds))

    async def wait_until(
        self, condition: Callable[[], bool], timeout: float, poll: float = 0.01
    ) -> bool:
        """Poll ``condition`` on this clock; True once it holds, False on timeout."""
        end = self.now() + timeout
        while True:
            if condition():
                return True
            now = self.now()
            if now >= end:
                return False
            await self.sleep_until(min(end, now + poll))

    def spawn(self, coro: Coroutine[Any, Any, Any], name: str | None = None) -> asyncio.Task:
        """Start a task that takes part in this clock's time (see module docs)."""
        return asyncio.get_running_loop().create_task(coro, name=name)

    async def wait_for_future(self, fut: "asyncio.Future[Any]", deadline: float) -> bool:
        """Wait for ``fut`` (work running in a thread) until ``deadline``; True once it is done.

        The real-time clock gives up at the deadline (the work goes on); the
        virtual clock waits for it -- simulated time stands still meanwhile, so
        computation costs no simulated time and the run stays deterministic."""
        await fut
        return True

    def ticker(self, rate_hz: float, start: float | None = None) -> "Ticker":
        return Ticker(self, rate_hz, start)

    @staticmethod
    def wall() -> float:
        """Wall-clock seconds (monotonic), to measure how long computation takes --
        also under the virtual clock, where simulated time stands still meanwhile."""
        return time.perf_counter()


class Ticker:
    """Fixed-rate deadlines ``start + k / rate``.

    A tick that comes too late for the following deadline(s) does not shift the
    schedule: the missed deadlines are skipped and counted as overruns, so a
    slow step shows up as gaps in ``Tick.index`` and in the clock's ``overruns``
    -- the loop never silently slows down.
    """

    def __init__(self, clock: Clock, rate_hz: float, start: float | None = None) -> None:
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"control rate must be a positive number of Hz, got {rate_hz!r}")
        self.clock = clock
        self.period = 1.0 / rate_hz
        self.start = clock.now() if start is None else start
        self._next = 0
        self.overruns = 0

    @property
    def next_deadline(self) -> float:
        """The deadline the next ``wait`` aims for (before any skipping)."""
        return self.start + self._next * self.period

    def count_overrun(self) -> None:
        """A step that did not get its work done by its deadline (e.g. a late policy answer)."""
        self.overruns += 1
        self.clock.overruns += 1

    async def wait(self) -> Tick:
        now = self.clock.now()
        index = self._next
        skipped = 0
        # Deadlines already behind us by more than a period are skipped (overruns).
        while self.start + (index + 1) * self.period <= now:
            index += 1
            skipped += 1
        if skipped:
            self.overruns += skipped
            self.clock.overruns += skipped
        scheduled = self.start + index * self.period
        actual = await self.clock.sleep_until(scheduled, precise=True)
        self._next = index + 1
        return Tick(index=index, scheduled=scheduled, actual=actual, skipped=skipped)


class RealtimeClock(Clock):
    """Wall-clock time with deadline sleep plus a short final spin."""

    realtime = True

    def __init__(self, spin_s: float = 0.003, switch_interval_s: float | None = 1e-4,
                 rt_priority: int = 0) -> None:
        super().__init__()
        self.spin_s = spin_s
        self._t0 = time.perf_counter()
        # A thread that holds the GIL (the episode writer, the live display) may
        # delay the spin by up to the interpreter's switch interval (5 ms by
        # default).  A short interval keeps deadlines sharp.
        if switch_interval_s is not None:
            sys.setswitchinterval(switch_interval_s)
        self.rt_priority = 0
        if rt_priority > 0:
            self.rt_priority = self._set_fifo(rt_priority)

    @staticmethod
    def _set_fifo(priority: int) -> int:
        """Run the calling (event-loop) thread under SCHED_FIFO, so other processes
        cannot preempt it in the middle of a deadline.  Needs root or CAP_SYS_NICE;
        without them the clock runs at normal priority and says so."""
        import logging
        import os

        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            return priority
        except (AttributeError, PermissionError, OSError) as e:
            logging.getLogger(__name__).warning(
                "real-time priority %d not granted (%s): running at normal priority", priority, e)
            return 0

    def now(self) -> float:
        return time.perf_counter() - self._t0

    async def wait_for_future(self, fut: "asyncio.Future[Any]", deadline: float) -> bool:
        remaining = deadline - self.now()
        if remaining > 0 and not fut.done():
            await asyncio.wait({fut}, timeout=remaining)
        return fut.done()

    async def sleep_until(self, deadline: float, *, precise: bool = False) -> float:
        remaining = deadline - self.now()
        if precise:
            if remaining > self.spin_s:
                await asyncio.sleep(remaining - self.spin_s)
            # Final stretch: spin.  Other tasks wait at most ``spin_s``.
            while True:
                now = self.now()
                if now >= deadline:
                    return now
        else:
            await asyncio.sleep(max(0.0, remaining))
            return self.now()


class VirtualClock(Clock):
    """Simulated time that jumps to the next deadline once every participant is parked."""

    realtime = False

    def __init__(self, start: float = 0.0) -> None:
        super().__init__()
        self._now = start
        # Entries: [deadline, seq, future, counts_as_parked_participant]
        self._heap: list[list] = []
        self._seq = itertools.count()
        self._tasks: set[asyncio.Task] = set()
        self._parked = 0   # participants currently parked in the clock
        self._hooks: list[Callable[[float], None]] = []

    def now(self) -> float:
        return self._now

    @property
    def participants(self) -> int:
        return len(self._tasks)

    def add_advance_hook(self, hook: Callable[[float], None]) -> None:
        """Call ``hook(t)`` each time, just before time jumps to ``t``.

        The simulator uses this to process its own events up to ``t`` in
        order, so that a sleeper woken at ``t`` sees every sample that
        arrived before it.
        """
        self._hooks.append(hook)

    def spawn(self, coro: Coroutine[Any, Any, Any], name: str | None = None) -> asyncio.Task:
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._participant_done)
        return task

    def _participant_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        self._maybe_advance()

    def sleep_until(self, deadline: float, *, precise: bool = False) -> Awaitable[float]:
        return self._park(deadline)

    async def _park(self, deadline: float) -> float:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        counted = asyncio.current_task() in self._tasks
        entry = [max(deadline, self._now), next(self._seq), fut, counted]
        heapq.heappush(self._heap, entry)
        if counted:
            self._parked += 1
        self._maybe_advance()
        try:
            await fut
        except asyncio.CancelledError:
            if entry[3]:            # still parked: un-count it, the entry is skipped on pop
                entry[3] = False
                self._parked -= 1
            fut.cancel()
            self._maybe_advance()
            raise
        return self._now

    def _maybe_advance(self) -> None:
        """Wake the earliest sleeper once no participant is busy."""
        while self._heap and self._parked >= len(self._tasks):
            entry = heapq.heappop(self._heap)
            deadline, _, fut, counted = entry
            if fut.done():          # cancelled while parked
                continue
            if counted:
                entry[3] = False
                self._parked -= 1
            for hook in self._hooks:
                hook(deadline)
            self._now = deadline
            fut.set_result(None)
            return


def make_clock(realtime: bool, rt_priority: int = 0) -> Clock:
    return RealtimeClock(rt_priority=rt_priority) if realtime else VirtualClock()


def utc_timestamp() -> str:
    """The wall-clock date and time now, in UTC, to the second, ISO 8601
    (``2026-12-15T13:40:17+00:00``): for file metadata, never for control timing."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")
