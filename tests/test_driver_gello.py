"""The Gello trigger driver and ``calibrate-trigger`` against a fake Dynamixel 2.0 bus on a pty.

The driver goes through the real dynamixel-sdk (PortHandler on the pty's slave
side, PacketHandler 2.0); the fake (tests/fakes/fake_dynamixel.py) parses the
instruction packets, checks their CRC and answers with status packets.  Waits
are condition polls with generous timeouts; assertions are on values and
counts.
"""

from __future__ import annotations

import asyncio
import io
import time
from pathlib import Path

import pytest
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, PacketHandler, PortHandler

from fakes.fake_dynamixel import FakeDynamixelBus, crc16, packet, stuff, unstuff
from squeezelab.clock import RealtimeClock
from squeezelab.config import ConfigError
from squeezelab.drivers.gello_trigger_config import GelloTriggerConfig
from squeezelab.devices import DeviceError
from squeezelab.drivers import gello_trigger
from squeezelab.drivers.gello_trigger import GelloTrigger, squeeze


def clock() -> RealtimeClock:
    return RealtimeClock(switch_interval_s=None)


def trigger_cfg(bus: FakeDynamixelBus, **over: object) -> GelloTriggerConfig:
    base = dict(port=bus.port, baud=57600, servo_id=7, open_deg=20.0, closed_deg=-22.0, poll_hz=150.0,
                retry_backoff_s=0.05, stale_after_s=0.3)
    base.update(over)
    return GelloTriggerConfig(**base)


async def until(cond, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        await asyncio.sleep(0.01)
    return True


# ---------------------------------------------------------------------------
# The fake's framing, checked against the protocol and the real SDK
# ---------------------------------------------------------------------------


def test_crc_and_stuffing_follow_the_protocol() -> None:
    # ROBOTIS e-Manual example: PING id 1 is FF FF FD 00 01 03 00 01 19 4E
    assert packet(1, 0x01, b"") == bytes.fromhex("FFFFFD000103000119 4E".replace(" ", ""))
    assert crc16(bytes.fromhex("FFFFFD0001030001")) == 0x4E19
    assert stuff(b"\x55\x00\xff\xff\xfd\x01") == b"\x55\x00\xff\xff\xfd\xfd\x01"
    assert unstuff(stuff(b"\xff\xff\xfd\xff\xff\xfd")) == b"\xff\xff\xfd\xff\xff\xfd"


@pytest.mark.realtime
def test_the_fake_serves_ping_read_and_sync_read_to_the_sdk() -> None:
    with FakeDynamixelBus(7, 8) as bus:
        bus.servo(7).position = 1234
        bus.servo(8).position = -77
        port = PortHandler(bus.port)
        assert port.openPort() and port.setBaudRate(57600)
        ph = PacketHandler(2.0)
        model, result, error = ph.ping(port, 7)
        assert (model, result, error) == (1200, COMM_SUCCESS, 0)
        raw, result, _ = ph.read4ByteTxRx(port, 8, 132)
        assert result == COMM_SUCCESS and raw == (1 << 32) - 77
        sync = GroupSyncRead(port, ph, 132, 4)
        assert sync.addParam(7) and sync.addParam(8)
        assert sync.txRxPacket() == COMM_SUCCESS
        assert sync.getData(7, 132, 4) == 1234 and sync.getData(8, 132, 4) == (1 << 32) - 77
        assert bus.sync_reads == 1 and bus.bad_crc_in == 0
        port.closePort()


# ---------------------------------------------------------------------------
# The driver
# ---------------------------------------------------------------------------


def test_squeeze_mapping() -> None:
    assert squeeze(20.0, 20.0, -22.0) == 0.0
    assert squeeze(-22.0, 20.0, -22.0) == 1.0
    assert squeeze(-1.0, 20.0, -22.0) == pytest.approx(0.5)
    assert squeeze(40.0, 20.0, -22.0) == 0.0 and squeeze(-60.0, 20.0, -22.0) == 1.0


@pytest.mark.realtime
async def test_reads_position_and_publishes_the_squeeze() -> None:
    with FakeDynamixelBus(7) as bus:
        bus.servo().set_degrees(-1.0)           # halfway between 20 and -22
        trig = GelloTrigger(trigger_cfg(bus), clock())
        await trig.connect()
        try:
            assert await until(lambda: trig.value.count >= 30)
            s = trig.value.latest()
            assert s is not None and s.value == pytest.approx(0.5, abs=360 / 4096 / 42)
            assert trig.angle.latest().value == pytest.approx(-1.0, abs=360 / 4096)
            bus.servo().set_degrees(-30.0)        # past the squeezed angle: clipped
            assert await until(lambda: trig.value.latest().value == 1.0)
            assert trig.is_fresh() and trig.healthy()
            assert bus.reads >= 30 and bus.bad_crc_in == 0   # the SDK's packets were all valid
            assert "XL330-M288-T" in trig.status().detail
        finally:
            await trig.disconnect()


@pytest.mark.realtime
async def test_poll_rate_is_at_least_100_hz_and_timestamps_increase() -> None:
    with FakeDynamixelBus(7) as bus:
        trig = GelloTrigger(trigger_cfg(bus, poll_hz=200.0), clock())
        await trig.connect()
        try:
            seen: list[tuple[int, float]] = []
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                s = trig.value.latest()
                if s is not None and (not seen or s.seq != seen[-1][0]):
                    seen.append((s.seq, s.t))
                await asyncio.sleep(0.005)
            ts = [t for _, t in seen]
            assert all(b > a for a, b in zip(ts, ts[1:]))
            # count-based rate: samples published per second of the stream's own timestamps
            assert trig.value.rate_hz() >= 100.0
        finally:
            await trig.disconnect()


@pytest.mark.realtime
async def test_byte_stuffed_positions_come_through() -> None:
    with FakeDynamixelBus(7) as bus:
        bus.servo().position = -131073          # 0xFFFDFFFF: on the wire FF FF FD FD FF
        trig = GelloTrigger(trigger_cfg(bus), clock())
        await trig.connect()
        try:
            assert await until(lambda: trig.angle.count > 5)
            assert trig.angle.latest().value == pytest.approx(-131073 * 360 / 4096)
            assert not trig.errors
        finally:
            await trig.disconnect()


@pytest.mark.realtime
async def test_corrupt_packets_are_counted_and_dropped() -> None:
    with FakeDynamixelBus(7) as bus:
        trig = GelloTrigger(trigger_cfg(bus), clock())
        await trig.connect()
        try:
            assert await until(lambda: trig.value.count > 5)
            bus.corrupt_next = 4
            assert await until(lambda: trig.errors["corrupt packet"] >= 4)
            n = trig.value.count
            assert await until(lambda: trig.value.count > n + 5)      # and it carries on
            assert trig.value.drop_reasons["corrupt packet"] >= 4
        finally:
            await trig.disconnect()


@pytest.mark.realtime
async def test_a_silent_servo_goes_stale_with_counted_errors_then_recovers() -> None:
    with FakeDynamixelBus(7) as bus:
        trig = GelloTrigger(trigger_cfg(bus), clock())
        await trig.connect()
        try:
            assert await until(lambda: trig.is_fresh())
            bus.silent = True
            assert await until(lambda: not trig.is_fresh())
            assert await until(lambda: trig.errors["no answer"] >= 3)
            st = trig.status()
            assert "stale" in st.detail and "no answer" in st.detail
            assert trig._thread is not None and trig._thread.is_alive()
            bus.silent = False
            assert await until(lambda: trig.is_fresh())
        finally:
            await trig.disconnect()


@pytest.mark.realtime
async def test_servo_error_bits_are_reported() -> None:
    with FakeDynamixelBus(7) as bus:
        bus.servo().error = 0x80                # hardware alert: data still valid
        trig = GelloTrigger(trigger_cfg(bus), clock())
        await trig.connect()
        try:
            assert await until(lambda: trig.value.count > 3)
            assert trig.hardware_alert and "hardware alert" in trig.status().detail
            bus.servo().error = 0x04            # data range error: no data
            assert await until(lambda: any(r.startswith("servo error: data range") for r in trig.errors))
        finally:
            await trig.disconnect()


@pytest.mark.realtime
async def test_connect_without_a_servo_fails_with_a_hint() -> None:
    with FakeDynamixelBus(3) as bus:            # id 7 is not on this bus
        trig = GelloTrigger(trigger_cfg(bus), clock())
        with pytest.raises(DeviceError, match="no answer from Dynamixel id 7") as e:
            await trig.connect()
        assert "baud" in (e.value.hint or "")
    trig = GelloTrigger(GelloTriggerConfig(port="/dev/ttyNO_SUCH_U2D2"), clock())
    with pytest.raises(DeviceError, match="no such port"):
        await trig.connect()


@pytest.mark.realtime
async def test_probe() -> None:
    with FakeDynamixelBus(7) as bus:
        bus.servo().set_degrees(5.0)
        st = await gello_trigger.probe(trigger_cfg(bus), clock(), timeout=3.0)
        assert st.connected and st.hint is None and st.rate_hz > 0
        assert "XL330-M288-T" in st.detail and "5.0 deg" in st.detail
        bus.silent = True
        t0 = time.monotonic()
        st = await gello_trigger.probe(trigger_cfg(bus), clock(), timeout=1.0)
        assert time.monotonic() - t0 < 1.5
        assert not st.connected and st.hint
    st = await gello_trigger.probe(GelloTriggerConfig(port="/dev/ttyNO_SUCH_U2D2"), clock(), timeout=1.0)
    assert not st.connected and "plugged in" in st.hint


def test_config_rejects_equal_angles() -> None:
    with pytest.raises(ValueError, match="differ"):
        GelloTriggerConfig(open_deg=10.0, closed_deg=10.2)


# ---------------------------------------------------------------------------
# squeezelab calibrate-trigger
# ---------------------------------------------------------------------------

RIG_TOML = """\
# my rig
[rig]
name = "bench"

[rig.trigger]
driver = "gello"
port = "{port}"   # the U2D2
servo_id = 7
open_deg = 20.0             # run `squeezelab calibrate-trigger` to measure these
closed_deg = -22.0

[protocol]
rate_hz = 15.0
"""


class OperatorStdin(io.StringIO):
    """stdin whose every line (an Enter press) first runs the next scripted operator action."""

    def __init__(self, actions: list) -> None:
        super().__init__()
        self.actions = list(actions)

    def readline(self, size: int = -1) -> str:  # type: ignore[override]
        if not self.actions:
            return ""
        self.actions.pop(0)()
        return "\n"


def run_cli(args: list[str], monkeypatch: pytest.MonkeyPatch, actions: list) -> int:
    from squeezelab.cli import main

    monkeypatch.setattr("sys.stdin", OperatorStdin(actions))
    return main(args)


@pytest.mark.realtime
def test_calibrate_trigger_writes_the_two_angles_and_keeps_the_rest(tmp_path: Path, monkeypatch, capsys) -> None:
    with FakeDynamixelBus(7) as bus:
        path = tmp_path / "rig.toml"
        path.write_text(RIG_TOML.format(port=bus.port), encoding="utf-8")
        rc = run_cli(["calibrate-trigger", "--config", str(path)], monkeypatch,
                     [lambda: bus.servo().set_degrees(31.5), lambda: bus.servo().set_degrees(-17.25)])
        out = capsys.readouterr().out
        assert rc == 0, out
    text = path.read_text(encoding="utf-8")
    # exactly the two values changed: comments, spacing and the other tables are untouched
    expected = RIG_TOML.format(port=bus.port).replace("open_deg = 20.0", "open_deg = 31.46").replace(
        "closed_deg = -22.0", "closed_deg = -17.23")
    assert text == expected
    from squeezelab.config import load_config

    t = load_config(path).rig.trigger
    assert t.open_deg == pytest.approx(31.5, abs=0.1) and t.closed_deg == pytest.approx(-17.25, abs=0.1)
    assert "# run `squeezelab calibrate-trigger` to measure these" in text
    assert "Wrote open_deg" in out


@pytest.mark.realtime
def test_calibrate_trigger_refuses_a_trigger_that_did_not_move(tmp_path: Path, monkeypatch, capsys) -> None:
    with FakeDynamixelBus(7) as bus:
        path = tmp_path / "rig.toml"
        original = RIG_TOML.format(port=bus.port)
        path.write_text(original, encoding="utf-8")
        rc = run_cli(["calibrate-trigger", "--config", str(path)], monkeypatch,
                     [lambda: bus.servo().set_degrees(10.0), lambda: bus.servo().set_degrees(10.5)])
        assert rc == 1
        assert "hardly moved" in capsys.readouterr().err
    assert path.read_text(encoding="utf-8") == original


def test_calibrate_trigger_needs_a_gello_config(tmp_path: Path, monkeypatch, capsys) -> None:
    path = tmp_path / "sim.toml"
    path.write_text("[rig.trigger]\ndriver = \"sim\"\n", encoding="utf-8")
    assert run_cli(["calibrate-trigger", "--config", str(path)], monkeypatch, []) == 2
    assert "needs the 'gello' trigger" in capsys.readouterr().err


def test_set_trigger_angles_edits_only_the_table() -> None:
    from squeezelab.cli.trigger import set_trigger_angles

    text = "[rig.trigger]\ndriver = \"gello\"\n\n[other]\nopen_deg = 1.0\n"
    out = set_trigger_angles(text, 12.0, -3.0)
    assert out == "[rig.trigger]\ndriver = \"gello\"\nopen_deg = 12.00\nclosed_deg = -3.00\n\n[other]\nopen_deg = 1.0\n"
    with pytest.raises(ConfigError, match=r"no \[rig.trigger\] table"):
        set_trigger_angles("[rig]\nname = 'x'\n", 1.0, 2.0)
