"""The clock: virtual time jumps exactly to deadlines; real time keeps deadlines and counts overruns."""

from __future__ import annotations

import asyncio
import time

import pytest

from squeezelab.clock import RealtimeClock, Ticker, VirtualClock


async def test_virtual_clock_wakes_participants_in_deadline_order():
    clock = VirtualClock()
    order: list[tuple[str, float]] = []

    async def sleeper(name: str, deadlines: list[float]) -> None:
        for d in deadlines:
            woke = await clock.sleep_until(d)
            order.append((name, woke))

    a = clock.spawn(sleeper("a", [0.3, 1.0]))
    b = clock.spawn(sleeper("b", [0.1, 0.5, 2.0]))
    await asyncio.gather(a, b)
    assert order == [("b", 0.1), ("a", 0.3), ("b", 0.5), ("a", 1.0), ("b", 2.0)]
    assert clock.now() == 2.0


async def test_virtual_time_stands_still_while_a_participant_is_busy():
    clock = VirtualClock()
    seen: list[float] = []

    async def busy() -> None:
        await clock.sleep_until(1.0)
        # Real work (a thread, the disk): simulated time must not move meanwhile.
        await asyncio.to_thread(time.sleep, 0.05)
        seen.append(clock.now())

    async def ticking() -> None:
        for k in range(1, 5):
            await clock.sleep_until(0.5 * k)
            seen.append(clock.now())

    await asyncio.gather(clock.spawn(busy()), clock.spawn(ticking()))
    # 'busy' resumed at t = 1.0 and finished before 1.5 was allowed to happen.
    assert seen == [0.5, 1.0, 1.0, 1.5, 2.0]


async def test_cancelled_sleeper_does_not_stall_the_clock():
    clock = VirtualClock()

    async def forever() -> None:
        await clock.sleep_until(100.0)

    async def short() -> float:
        await clock.sleep_until(1.0)
        return clock.now()

    f = clock.spawn(forever())
    s = clock.spawn(short())
    await asyncio.sleep(0)
    f.cancel()
    assert await asyncio.wait_for(s, 1.0) == 1.0


async def test_advance_hook_runs_before_the_sleeper_wakes():
    clock = VirtualClock()
    hooked: list[float] = []
    clock.add_advance_hook(hooked.append)

    async def run() -> float:
        await clock.sleep_until(0.25)
        assert hooked[-1] == 0.25          # the simulator got there first
        return clock.now()

    assert await clock.spawn(run()) == 0.25


async def test_wait_until_polls_on_the_clock():
    clock = VirtualClock()
    state = {"ready": False}

    async def setter() -> None:
        await clock.sleep_until(2.0)
        state["ready"] = True

    async def waiter() -> tuple[bool, float]:
        ok = await clock.wait_until(lambda: state["ready"], timeout=5.0, poll=0.1)
        return ok, clock.now()

    _, (ok, t) = await asyncio.gather(clock.spawn(setter()), clock.spawn(waiter()))
    assert ok and 2.0 <= t <= 2.1 + 1e-9
    assert not await clock.spawn(clock.wait_until(lambda: False, timeout=1.0))


async def test_ticker_skips_missed_deadlines_and_counts_them_virtual():
    clock = VirtualClock()

    async def run() -> list:
        ticker = clock.ticker(10.0, start=0.0)
        ticks = [await ticker.wait()]
        await clock.sleep_until(0.35)          # a step that overran three deadlines
        ticks.append(await ticker.wait())
        ticks.append(await ticker.wait())
        return ticks

    ticks = await clock.spawn(run())
    # 0.1 and 0.2 were missed entirely (skipped, counted); 0.3 runs late, at 0.35;
    # the schedule then continues on its grid.
    assert [t.index for t in ticks] == [0, 3, 4]
    assert ticks[1].skipped == 2 and clock.overruns == 2
    assert ticks[1].scheduled == pytest.approx(0.3) and ticks[1].actual == pytest.approx(0.35)
    assert ticks[2].scheduled == pytest.approx(0.4) and ticks[2].lateness == 0.0


def test_ticker_rejects_a_bad_rate():
    with pytest.raises(ValueError):
        Ticker(VirtualClock(), 0.0)


async def test_realtime_precise_sleep_is_never_early_and_counts_overruns():
    clock = RealtimeClock(switch_interval_s=None)
    ticker = clock.ticker(50.0)
    late = []
    for _ in range(10):
        tick = await ticker.wait()
        assert tick.actual >= tick.scheduled
        late.append(tick.lateness)
    # Generous bound: the point is that the final spin lands on the deadline, not the exact figure.
    assert max(late) < 0.02
    # A slow step (0.1 s at 50 Hz) skips deadlines, keeps the grid, and is counted.
    await asyncio.to_thread(time.sleep, 0.1)
    tick = await ticker.wait()
    assert tick.skipped >= 3 and clock.overruns >= 3
    assert (tick.scheduled - ticker.start) * 50.0 == pytest.approx(round((tick.scheduled - ticker.start) * 50.0))
