"""The Kern PCB driver against a fake scale on a pty: line parsing, resynchronisation, modes, tare."""

from __future__ import annotations

import errno
import logging

import pytest

from fakes.fake_kern import ERROR_LINE, FakeKernScale, kern_line
from squeezelab.clock import RealtimeClock
from squeezelab.drivers.kern_scale_config import KernScaleConfig
from squeezelab.devices import DeviceError
from squeezelab.drivers import kern_scale
from squeezelab.drivers._serial import port_hint
from squeezelab.drivers.kern_scale import Drop, ErrorLine, KernParser, KernScale, Reading, parse_body

WAIT = 10.0     # generous: the machine may be busy


def published(dev: KernScale) -> list[tuple[float, bool]]:
    return [(s.value.grams, s.value.stable) for s in dev.weight.drain()]


def is_contiguous_run(sub: list, full: list) -> bool:
    """``sub`` appears in ``full`` as one unbroken run, in order."""
    if not sub:
        return True
    n = len(sub)
    return any(full[k:k + n] == sub for k in range(len(full) - n + 1))


@pytest.fixture
def clock() -> RealtimeClock:
    return RealtimeClock()


# ---------------------------------------------------------------------------
# The line format, without any port
# ---------------------------------------------------------------------------


def test_parse_body_columns() -> None:
    assert parse_body(kern_line(123.4)[:-2]) == Reading(123.4, True)
    assert parse_body(kern_line(-0.7)[:-2]) == Reading(-0.7, True)
    assert parse_body(kern_line(55.0, stable=False)[:-2]) == Reading(55.0, False)
    assert parse_body(kern_line(12.0, mark="M")[:-2]) == Reading(12.0, True)
    assert parse_body(ERROR_LINE[:-2]) == ErrorLine()
    # Columns checked one by one
    assert isinstance(parse_body(b"X " + b"      12.0" + b" g  "), Drop)      # col 1
    assert isinstance(parse_body(b" +" + b"      12.0" + b" g  "), Drop)      # col 2
    assert isinstance(parse_body(b"  " + b"      12.0" + b"xg  "), Drop)      # col 13
    assert isinstance(parse_body(b"  " + b"    1x.0  " + b" g  "), Drop)      # value
    assert isinstance(parse_body(b"  " + b"       nan" + b" g  "), Drop)      # value
    assert parse_body(kern_line(3.0, unit="pcs")[:-2]).reason.startswith("unit 'pcs'")
    assert parse_body(b"  12.0 g").reason == "short line"


def test_parser_reassembles_any_chunking() -> None:
    lines = [kern_line(1.5), kern_line(-2.25, decimals=2), kern_line(3.0, stable=False), ERROR_LINE, kern_line(4.0)]
    stream = b"".join(lines)
    expected = KernParser().feed(stream)
    assert [type(e) for e in expected] == [Reading, Reading, Reading, ErrorLine, Reading]
    for size in (1, 2, 5, 7, 17, 18, 19):
        p = KernParser()
        got = []
        for i in range(0, len(stream), size):
            got += p.feed(stream[i:i + size])
        assert got == expected, size


def test_parser_resynchronises_after_garbage() -> None:
    p = KernParser()
    events = p.feed(b"\x00\xffjunk" + kern_line(10.0) + b"5.0 g  \r\n" + kern_line(11.0) + b"z" * 200)
    events += p.feed(kern_line(12.0))
    readings = [e for e in events if isinstance(e, Reading)]
    drops = [e for e in events if isinstance(e, Drop)]
    assert [r.grams for r in readings] == [10.0, 11.0, 12.0]
    assert {d.reason for d in drops} >= {"garbage before a line", "short line", "garbage without line end"}


# ---------------------------------------------------------------------------
# The driver against the fake scale
# ---------------------------------------------------------------------------


def kern_cfg(port: str, **kw) -> KernScaleConfig:
    return KernScaleConfig(port=port, answer_timeout_s=WAIT, tare_timeout_s=WAIT, **kw)


@pytest.mark.realtime
async def test_continuous_readings_in_order(clock: RealtimeClock) -> None:
    values = iter(range(10_000))
    with FakeKernScale(rate_hz=20.0, weight=lambda: 100.0 + 0.1 * next(values)) as fake:
        dev = KernScale(kern_cfg(fake.port), clock)
        await dev.connect()
        try:
            assert await clock.wait_until(lambda: dev.weight.count >= 15, WAIT)
            got = published(dev)
            assert dev.weight.rate_hz() > 5.0
            age = clock.now() - dev.weight.latest().t
        finally:
            await dev.disconnect()
    assert len(got) >= 15
    assert is_contiguous_run(got, fake.sent)         # nothing lost, nothing invented, in order
    assert all(stable for _, stable in got)
    assert 0 <= age < 1.0
    assert dev.weight.dropped <= 1                  # at most the line cut when the port opened


@pytest.mark.realtime
async def test_garbage_and_split_lines(clock: RealtimeClock) -> None:
    with FakeKernScale(rate_hz=20.0, weight=lambda: 42.0, split=True) as fake:
        dev = KernScale(kern_cfg(fake.port), clock)
        await dev.connect()
        try:
            assert await clock.wait_until(lambda: dev.weight.count >= 3, WAIT)
            drops0 = dev.weight.dropped
            for junk in (b"\x00\xff\xaa junk", b"\r\n", b" 12.3 g  \r\n", b"\xfe" * 150, b"\r\n\r\n"):
                fake.inject(junk)
                n = dev.weight.count
                assert await clock.wait_until(lambda: dev.weight.count >= n + 2, WAIT)
            got = published(dev)
        finally:
            await dev.disconnect()
    assert dev.weight.dropped >= drops0 + 5         # every injection counted
    assert {g for g, _ in got} == {42.0}            # no garbage ever published as a reading
    assert dev._reader is None                      # disconnected cleanly


@pytest.mark.realtime
async def test_error_lines_counted_and_logged(clock: RealtimeClock, caplog: pytest.LogCaptureFixture) -> None:
    with FakeKernScale(rate_hz=20.0, weight=lambda: 5.0) as fake:
        dev = KernScale(kern_cfg(fake.port), clock)
        await dev.connect()
        try:
            with caplog.at_level(logging.WARNING, logger="squeezelab.drivers.kern_scale"):
                fake.error(3)
                assert await clock.wait_until(lambda: dev.errors >= 3, WAIT)
                n = dev.weight.count
                assert await clock.wait_until(lambda: dev.weight.count > n, WAIT)
            got = published(dev)
            status = dev.status()
        finally:
            await dev.disconnect()
    assert dev.errors == 3
    assert "Error" in caplog.text
    assert {g for g, _ in got} == {5.0}
    assert "3 Error" in status.detail


@pytest.mark.realtime
async def test_unstable_flag(clock: RealtimeClock) -> None:
    flips = iter(range(10_000))
    with FakeKernScale(rate_hz=20.0, weight=lambda: 7.5, stable=lambda: next(flips) % 3 != 0) as fake:
        dev = KernScale(kern_cfg(fake.port), clock)
        await dev.connect()
        try:
            assert await clock.wait_until(lambda: dev.weight.count >= 12, WAIT)
            got = published(dev)
        finally:
            await dev.disconnect()
    assert is_contiguous_run(got, fake.sent)
    assert {s for _, s in got} == {True, False}


@pytest.mark.realtime
async def test_polled_mode_sends_bare_w(clock: RealtimeClock) -> None:
    with FakeKernScale(mode="polled", weight=lambda: 250.0) as fake:
        dev = KernScale(kern_cfg(fake.port, mode="polled", poll_hz=10.0), clock)
        await dev.connect()
        task = clock.spawn(dev.run())
        try:
            assert await clock.wait_until(lambda: dev.weight.count >= 8, WAIT)
        finally:
            task.cancel()
            await dev.disconnect()
    assert fake.polls >= 8
    assert set(bytes(fake.received)) == {ord("w")}           # single characters, no CR LF
    assert {g for g, _ in published(dev)} == {250.0}


@pytest.mark.realtime
@pytest.mark.parametrize("mode", ["continuous", "polled"])
async def test_tare(clock: RealtimeClock, mode: str) -> None:
    with FakeKernScale(mode=mode, rate_hz=20.0, weight=lambda: 100.0) as fake:
        dev = KernScale(kern_cfg(fake.port, mode=mode, poll_hz=10.0), clock)
        await dev.connect()
        task = clock.spawn(dev.run())
        try:
            assert await clock.wait_until(lambda: dev.weight.count >= 2, WAIT)
            assert dev.weight.latest().value.grams == 100.0
            t_sent = clock.now()
            await dev.tare()
            after = dev.weight.latest()
        finally:
            task.cancel()
            await dev.disconnect()
    assert fake.tares == 1
    assert after.t > t_sent and after.value.grams == 0.0


@pytest.mark.realtime
async def test_unplug_and_replug(clock: RealtimeClock) -> None:
    with FakeKernScale(rate_hz=20.0, weight=lambda: 3.0) as fake:
        dev = KernScale(kern_cfg(fake.port), clock)
        await dev.connect()
        try:
            assert await clock.wait_until(lambda: dev.weight.count >= 2, WAIT)
            fake.unplug()
            assert await clock.wait_until(lambda: not dev.status().connected, WAIT)
            assert dev._reader is not None and dev._reader.failures >= 1    # noticed, no crash
            fake.replug()
            n = dev.weight.count
            assert await clock.wait_until(lambda: dev.weight.count >= n + 3, WAIT)
            assert dev.status().connected
        finally:
            await dev.disconnect()
    assert dev._reader is None


@pytest.mark.realtime
async def test_no_answer_hints_at_mode_and_baud(clock: RealtimeClock) -> None:
    with FakeKernScale(mode="polled") as fake:       # a scale not set to AU PC stays silent
        dev = KernScale(KernScaleConfig(port=fake.port, answer_timeout_s=0.5), clock)
        with pytest.raises(DeviceError) as err:
            await dev.connect()
    assert "AU PC" in err.value.hint and "9600" in err.value.hint
    assert dev._reader is None


async def test_missing_port_is_a_clear_error(clock: RealtimeClock, tmp_path) -> None:
    dev = KernScale(KernScaleConfig(port=str(tmp_path / "ttyUSB7")), clock)
    with pytest.raises(DeviceError) as err:
        await dev.connect()
    assert "no such port" in err.value.hint


def test_port_hints() -> None:
    assert "dialout" in port_hint(PermissionError(errno.EACCES, "Permission denied"), "/dev/ttyUSB0")
    assert "no such port" in port_hint(FileNotFoundError(errno.ENOENT, "No such file"), "/dev/ttyUSB0")
    assert "in use" in port_hint(OSError(errno.EBUSY, "busy"), "/dev/ttyUSB0")


@pytest.mark.realtime
async def test_probe(clock: RealtimeClock, tmp_path) -> None:
    with FakeKernScale(rate_hz=20.0, weight=lambda: 1.0) as fake:
        ok = await kern_scale.probe(KernScaleConfig(port=fake.port), clock, 3.0)
    assert ok.connected and ok.rate_hz > 0 and ok.driver == "kern" and fake.port in ok.where
    missing = await kern_scale.probe(KernScaleConfig(port=str(tmp_path / "nope")), clock, 1.0)
    assert not missing.connected and "no such port" in missing.hint
