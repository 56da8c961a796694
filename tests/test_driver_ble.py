"""The BLE bottle driver through bleak's backend seam, against a fake peripheral.

The driver runs unchanged on bleak's public API (BleakScanner.find_device_by_*,
BleakClient(..., backend=...), start_notify by UUID); only the backend classes
under it are fakes (tests/fakes/fake_ble.py).
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct

import pytest
from bleak import BleakClient, BleakScanner
from pydantic import ValidationError

from fakes.fake_ble import PRESSURE_CHAR, FakeAir, FakeBottle
from squeezelab.clock import RealtimeClock
from squeezelab.drivers.ble_bottle_config import BleBottleConfig
from squeezelab.devices import DeviceError
from squeezelab.drivers import ble_bottle
from squeezelab.drivers.ble_bottle import Backoff, BleakBackends, BleBottle, PayloadDecoder

WAIT = 10.0


class Ramp:
    """A pressure (mbar) and temperature (degC) that change with every notification."""

    def __init__(self) -> None:
        self.k = 0

    def __call__(self) -> tuple[float, float]:
        self.k += 1
        return 1000.0 + 0.37 * self.k, 21.0 + 0.01 * self.k


def decoded(payloads: list[bytes]) -> list[tuple[float, float]]:
    out = []
    for p in payloads:
        if len(p) == 8:
            mbar, degc = struct.unpack("<ff", p)
            if math.isfinite(mbar) and math.isfinite(degc) and 10.0 <= mbar <= 15000.0:
                out.append((float(mbar) * 100.0, float(degc)))
    return out


def is_contiguous_run(sub: list, full: list) -> bool:
    n = len(sub)
    return n == 0 or any(full[k:k + n] == sub for k in range(len(full) - n + 1))


@pytest.fixture
def clock() -> RealtimeClock:
    return RealtimeClock()


@pytest.fixture
async def rig():
    """A fake bottle in the air, the backends that reach it, and a cleanup."""
    air = FakeAir()
    bottle = air.add(FakeBottle(rate_hz=50.0, source=Ramp())).start()
    client, scanner = air.backends()
    yield air, bottle, BleakBackends(client=client, scanner=scanner)
    await bottle.stop()


def cfg_for(bottle: FakeBottle, **kw) -> BleBottleConfig:
    base = dict(address=bottle.address, scan_timeout_s=1.0, connect_timeout_s=2.0, reconnect_min_s=0.05,
                reconnect_max_s=0.4, first_sample_timeout_s=3.0, silent_reconnect_s=0.6, stale_after_s=0.25)
    base.update(kw)
    return BleBottleConfig(**base)


class Running:
    """Connect a driver and run its background task for the body of a ``with``."""

    def __init__(self, dev: BleBottle) -> None:
        self.dev = dev
        self.task: asyncio.Task | None = None

    async def __aenter__(self) -> BleBottle:
        await self.dev.connect()
        self.task = self.dev.clock.spawn(self.dev.run())
        return self.dev

    async def __aexit__(self, *exc: object) -> None:
        assert self.task is not None
        self.task.cancel()
        try:
            await self.task
        except asyncio.CancelledError:
            pass
        await self.dev.disconnect()


# ---------------------------------------------------------------------------


@pytest.mark.realtime
async def test_fake_backend_round_trip(rig) -> None:
    """The fake is honest to bleak: scan, connect, notify and read through BleakScanner/BleakClient."""
    air, bottle, backends = rig
    device = await BleakScanner.find_device_by_name(bottle.name, timeout=2.0, backend=backends.scanner)
    assert device is not None and device.address == bottle.address
    got: list[bytes] = []
    async with BleakClient(device, backend=backends.client) as client:
        assert client.is_connected and client.services.get_characteristic(PRESSURE_CHAR) is not None
        await client.start_notify(PRESSURE_CHAR, lambda _c, data: got.append(bytes(data)))
        for _ in range(200):
            if len(got) >= 3:
                break
            await asyncio.sleep(0.02)
        assert len(await client.read_gatt_char(PRESSURE_CHAR)) == 8
    assert len(got) >= 3 and got == bottle.sent[:len(got)]
    assert not bottle.connected and bottle.advertising


@pytest.mark.realtime
async def test_decoding_rate_and_timestamps(rig, clock: RealtimeClock) -> None:
    air, bottle, backends = rig
    async with Running(BleBottle(cfg_for(bottle), clock, backends)) as dev:
        assert await clock.wait_until(lambda: dev.pressure.count >= 40, WAIT)
        samples = dev.pressure.drain()
        temps = [s.value for s in [dev.temperature.latest()]]
        rate = dev.pressure.rate_hz()
        healthy = dev.healthy()
        status = dev.status()
    values = [s.value for s in samples]
    sent = decoded(bottle.sent)
    assert is_contiguous_run(values, [p for p, _ in sent])          # Pa = mbar x 100, every one, in order
    assert temps[0] in [t for _, t in sent]
    times = [s.t for s in samples]
    assert all(b > a for a, b in zip(times, times[1:]))
    assert 25.0 < rate < 100.0                                       # the bottle notifies at 50 Hz
    assert healthy and status.connected and status.rate_hz == pytest.approx(rate, rel=0.5)
    assert dev.pressure.dropped == 0


@pytest.mark.realtime
async def test_connect_by_name(rig, clock: RealtimeClock) -> None:
    air, bottle, backends = rig
    async with Running(BleBottle(cfg_for(bottle, address=None, name=bottle.name), clock, backends)) as dev:
        assert await clock.wait_until(lambda: dev.pressure.count >= 3, WAIT)
    wrong = BleBottle(cfg_for(bottle, address=None, name="SomeOtherBottle", scan_timeout_s=0.3), clock, backends)
    with pytest.raises(DeviceError) as err:
        await wrong.connect()
    assert "not found" in str(err.value) and "switched on" in err.value.hint


@pytest.mark.realtime
async def test_malformed_payloads_are_counted_drops(rig, clock: RealtimeClock,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    air, bottle, backends = rig
    bad = [b"", b"\x00" * 7, b"\x00" * 9, struct.pack("<ff", math.nan, 20.0), struct.pack("<ff", math.inf, 20.0),
           struct.pack("<ff", 1013.0, math.nan), struct.pack("<ff", -5.0, 20.0), struct.pack("<ff", 1e9, 20.0)]
    with caplog.at_level(logging.WARNING, logger="squeezelab.drivers.ble_bottle"):
        async with Running(BleBottle(cfg_for(bottle), clock, backends)) as dev:
            assert await clock.wait_until(lambda: dev.pressure.count >= 3, WAIT)
            dev.pressure.drain()
            bottle.inject(*bad)
            assert await clock.wait_until(lambda: dev.pressure.dropped >= len(bad), WAIT)
            n = dev.pressure.count
            assert await clock.wait_until(lambda: dev.pressure.count >= n + 5, WAIT)     # still streaming
            values = [s.value for s in dev.pressure.drain()]
            link_up = dev.link_up
    assert dev.pressure.dropped == len(bad)
    assert dev.pressure.drop_reasons == {"length 0, expected 8": 1, "length 7, expected 8": 1,
                                         "length 9, expected 8": 1, "non-finite value": 3,
                                         "pressure out of range": 2}
    assert all(math.isfinite(v) and 90_000 < v < 200_000 for v in values)   # no garbage published
    assert link_up
    assert "dropped notification" in caplog.text


@pytest.mark.realtime
async def test_link_drop_sets_link_down_at_once_then_reconnects(rig, clock: RealtimeClock) -> None:
    air, bottle, backends = rig
    async with Running(BleBottle(cfg_for(bottle), clock, backends)) as dev:
        assert await clock.wait_until(lambda: dev.pressure.count >= 5, WAIT)
        scans = air.scans
        bottle.drop_link(down_for=0.8)
        assert dev.link_up is False and not dev.healthy()          # at once, before any await
        count_at_drop = dev.pressure.count
        assert await clock.wait_until(lambda: dev.link_up, WAIT)
        assert await clock.wait_until(lambda: dev.pressure.count >= count_at_drop + 5, WAIT)
        assert dev.healthy()
    assert dev.connects == 2 and bottle.connects == 2 and dev.link_losses == 1
    assert air.scans > scans                                        # re-scanned before reconnecting


@pytest.mark.realtime
async def test_reconnect_backs_off_while_the_bottle_is_away(rig, clock: RealtimeClock,
                                                            caplog: pytest.LogCaptureFixture) -> None:
    air, bottle, backends = rig
    with caplog.at_level(logging.WARNING, logger="squeezelab.drivers.ble_bottle"):
        async with Running(BleBottle(cfg_for(bottle, scan_timeout_s=0.2), clock, backends)) as dev:
            assert await clock.wait_until(lambda: dev.pressure.count >= 3, WAIT)
            scans = air.scans
            bottle.drop_link(down_for=2.0)
            assert await clock.wait_until(lambda: dev.link_up, WAIT)
    failed = caplog.text.count("reconnect failed")
    # Delays 0.05, 0.1, 0.2, 0.4, 0.4 ... plus a 0.2 s scan each: a few tries in 2 s, not a busy loop.
    assert 2 <= failed <= 8
    assert air.scans - scans == failed + 1


@pytest.mark.realtime
async def test_stale_then_silent_link_is_reconnected(rig, clock: RealtimeClock) -> None:
    air, bottle, backends = rig
    async with Running(BleBottle(cfg_for(bottle), clock, backends)) as dev:
        assert await clock.wait_until(lambda: dev.pressure.count >= 3, WAIT)
        bottle.paused = True                                          # connected, but no notifications
        assert await clock.wait_until(lambda: not dev.is_fresh(), WAIT)
        assert not dev.healthy()
        assert await clock.wait_until(lambda: dev.link_losses >= 1, WAIT)    # silent for 0.6 s: reconnect
        assert not dev.link_up
        bottle.paused = False
        assert await clock.wait_until(lambda: dev.healthy(), WAIT)
    assert dev.connects >= 2


@pytest.mark.realtime
async def test_disconnect_is_final_and_idempotent(rig, clock: RealtimeClock) -> None:
    air, bottle, backends = rig
    dev = BleBottle(cfg_for(bottle), clock, backends)
    async with Running(dev):
        assert await clock.wait_until(lambda: dev.pressure.count >= 3, WAIT)
    await dev.disconnect()
    attempts = air.connect_attempts
    await asyncio.sleep(0.3)
    assert not bottle.connected and not dev.link_up and air.connect_attempts == attempts


@pytest.mark.realtime
@pytest.mark.parametrize("broken, words", [("adapter", "adapter"), ("bluez", "BlueZ")])
async def test_no_bluetooth_stack_is_a_clear_error(rig, clock: RealtimeClock, broken: str, words: str) -> None:
    air, bottle, backends = rig
    setattr(air, broken, False)
    with pytest.raises(DeviceError) as err:
        await BleBottle(cfg_for(bottle), clock, backends).connect()
    assert words in err.value.hint


@pytest.mark.realtime
async def test_probe(rig, clock: RealtimeClock, monkeypatch: pytest.MonkeyPatch) -> None:
    air, bottle, backends = rig
    monkeypatch.setattr(ble_bottle, "DEFAULT_BACKENDS", backends)
    cfg = cfg_for(bottle)
    status = await ble_bottle.probe(cfg, clock, 2.0)
    assert status.connected and status.rate_hz > 10 and status.where == bottle.address
    assert not bottle.connected                                       # the probe let go
    bottle.advertising = False
    gone = await ble_bottle.probe(cfg, clock, 1.0)
    assert not gone.connected and gone.hint


def test_backoff_schedule() -> None:
    b = Backoff(0.5, 10.0)
    assert [b.next() for _ in range(7)] == [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0]
    b.reset()
    assert b.next() == 0.5


def test_payload_decoder_and_format_checks() -> None:
    d = PayloadDecoder("<ff", 100.0, (1_000.0, 1_500_000.0))
    assert d.decode(struct.pack("<ff", 1013.25, 22.5)) == (pytest.approx(101325.0), 22.5)
    d16 = PayloadDecoder("<H", 10.0, (1_000.0, 1_500_000.0))           # a 0.1 mbar integer, no temperature
    assert d16.decode(struct.pack("<H", 10132)) == (101320.0, None)
    for bad in ("<fs", "<", "not a format", "<ffff"):
        with pytest.raises(ValidationError):
            BleBottleConfig(address="AA:BB", payload_format=bad)
    with pytest.raises(ValidationError):
        BleBottleConfig(address="AA:BB", reconnect_min_s=5.0, reconnect_max_s=1.0)
