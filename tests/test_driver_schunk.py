"""The Schunk EGK 40 driver against a pymodbus server holding the BKS register map.

Everything goes over real Modbus RTU frames on a loopback TCP "cable"
(``socket://``, opened by pymodbus' *serial* client through pyserial); the fake
(tests/fakes/fake_bks.py) moves its jaws toward ``set_pos`` at ``set_vel`` when
MOVE_POS is written, and can go silent, corrupt CRCs, block a move or report
an error code.  Waits are condition polls with generous timeouts; the
assertions are on values and counts.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import AsyncIterator

import pytest

from fakes.fake_bks import CMD_ACK, CMD_MOVE_POS, CMD_STOP, ERR_MOVE_BLOCKED, FakeBKS
from squeezelab.clock import RealtimeClock
from squeezelab import registry
from squeezelab.config import Config
from squeezelab.drivers.schunk_egk_config import SchunkConfig
from squeezelab.devices import DeviceError
from squeezelab.drivers import schunk_egk
from squeezelab.drivers.schunk_egk import SchunkEGK, decode, describe_error, encode


def clock() -> RealtimeClock:
    return RealtimeClock(switch_interval_s=None)


def cfg_for(fake: FakeBKS, **over: object) -> SchunkConfig:
    # Loopback is fast, but the test machine is shared: answer timeouts are generous.
    base = dict(port=fake.url, slave=fake.slave, timeout_s=0.25, retries=0, connect_timeout_s=5.0)
    base.update(over)
    return SchunkConfig(**base)


@contextlib.asynccontextmanager
async def rig(fake_kw: dict | None = None, **cfg_over: object) -> AsyncIterator[tuple[FakeBKS, SchunkEGK, asyncio.Task]]:
    fake = await FakeBKS(**(fake_kw or {})).start()
    g = SchunkEGK(cfg_for(fake, **cfg_over), clock())
    task: asyncio.Task | None = None
    try:
        await g.connect()
        task = asyncio.create_task(g.run())
        yield fake, g, task
    finally:
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await g.disconnect()
        await fake.stop()


async def until(cond, timeout: float = 10.0) -> bool:
    end = asyncio.get_running_loop().time() + timeout
    while not cond():
        if asyncio.get_running_loop().time() > end:
            return False
        await asyncio.sleep(0.01)
    return True


# ---------------------------------------------------------------------------
# Packing and error codes
# ---------------------------------------------------------------------------


def test_register_packing_matches_the_bks_convention() -> None:
    # hardware.md / bkstools: 12.5 mm is [0x0000, 0x4841]; a UINT16 command is its LE bytes in one register.
    assert encode("f", 12.5) == [0x0000, 0x4841]
    assert encode("H", 0xB0) == [0xB000]
    assert encode("B", 0xF4) == [0xF400]
    for x in (0.0, -3.25, 82.9, 1e-3):
        assert decode("f", encode("f", x)) == pytest.approx(x, rel=1e-6)
    assert decode("B", [0xEF00]) == 0xEF


def test_error_codes_are_decoded_and_unknown_ones_shown_in_hex() -> None:
    assert "ERR_MOVE_BLOCKED" in describe_error(0xF4)
    assert "ERR_COMM_LOST" in describe_error(0xEF)
    assert describe_error(0x77) == "unknown error code 0x77"


# ---------------------------------------------------------------------------
# Connect, move, keep-alive
# ---------------------------------------------------------------------------


@pytest.mark.realtime
async def test_connect_reads_the_stroke_and_acknowledges() -> None:
    async with rig({"max_pos": 75.0, "start_pos": 15.0}) as (fake, g, _):
        assert g.max_pos == pytest.approx(75.0)
        assert g.max_width == pytest.approx(75.0) and g.min_width == 0.0
        assert g.module == "EGK_40_M_B"
        assert fake.commands[0] == CMD_ACK
        s = g.width.latest()
        assert s is not None and s.value == pytest.approx(75.0 - 15.0, abs=1e-4)


@pytest.mark.realtime
async def test_command_moves_the_jaws_to_the_width() -> None:
    async with rig({"max_pos": 80.0, "start_pos": 0.0, "max_vel": 200.0}) as (fake, g, _):
        ok = await g.move_to(52.0, 150.0, tol_mm=0.05, timeout=10.0)
        assert ok
        # set_pos = max_pos - width, at the commanded speed
        assert fake.moves[-1] == (pytest.approx(28.0), pytest.approx(150.0))
        assert fake.position() == pytest.approx(28.0, abs=1e-4)
        assert CMD_MOVE_POS in fake.commands


@pytest.mark.realtime
async def test_command_returns_without_bus_traffic_and_the_latest_target_wins() -> None:
    async with rig({"max_pos": 80.0, "max_vel": 200.0}) as (fake, g, _):
        await until(lambda: fake.pos_reads > 2)
        before = fake.requests
        await g.command(70.0, 100.0)        # no await inside command(): nothing runs in between
        await g.command(40.0, 100.0)
        assert fake.requests == before
        assert await until(lambda: len(fake.moves) >= 1)
        await until(lambda: not fake.moving)
        assert [m[0] for m in fake.moves] == [pytest.approx(40.0)]   # 80 - 40; the 70 mm target never went out


@pytest.mark.realtime
async def test_keep_alive_polls_keep_the_module_from_dropping_communication() -> None:
    async with rig({"comm_timeout_s": 0.5}) as (fake, g, _):
        # the fake counts a read when it answers; the driver publishes it only after parsing
        # the reply, so wait on the driver's side too instead of racing the last answer
        assert await until(lambda: fake.pos_reads >= 25 and g.width.count >= 25)
        assert fake.comm_losses == 0 and fake.err_code == 0
    # and the fake's watchdog does fire once the polling stops
    fake2 = await FakeBKS(comm_timeout_s=0.2).start()
    try:
        g2 = SchunkEGK(cfg_for(fake2), clock())
        await g2.connect()                      # no run(): no keep-alive
        await asyncio.sleep(0.4)
        await g2._poll()
        assert fake2.comm_losses == 1
        assert "ERR_COMM_LOST" in describe_error(g2.err_code)
        await g2.disconnect()
    finally:
        await fake2.stop()


# ---------------------------------------------------------------------------
# Errors, re-ACK, faults
# ---------------------------------------------------------------------------


@pytest.mark.realtime
async def test_an_error_code_faults_the_gripper_until_acknowledged() -> None:
    async with rig() as (fake, g, task):
        fake.inject_error(0x6D)                 # motor temperature too high
        assert await until(lambda: g.fault is not None)
        assert "ERR_MOT_TEMP_HI" in g.fault
        assert "ERR_MOT_TEMP_HI" in g.status().detail
        with pytest.raises(DeviceError, match="ERR_MOT_TEMP_HI"):
            await g.command(40.0, 10.0)
        await g.acknowledge()
        assert g.fault is None and fake.err_code == 0
        await g.command(40.0, 10.0)
        assert await until(lambda: len(fake.moves) == 1)
        assert not task.done()


@pytest.mark.realtime
async def test_an_error_ack_cannot_clear_stays_a_fault() -> None:
    async with rig({"sticky_error": True}) as (fake, g, _):
        fake.inject_error(0x7E)                 # power stage
        assert await until(lambda: g.fault is not None)
        with pytest.raises(DeviceError, match="ERR_POWER_STAGE"):
            await g.acknowledge()
        with pytest.raises(DeviceError):
            await g.command(10.0, 10.0)


@pytest.mark.realtime
async def test_a_blocked_move_is_re_acknowledged_then_faults_after_max_reacks() -> None:
    fake_kw = {"max_pos": 80.0, "block_at": 30.0, "max_vel": 200.0}
    async with rig(fake_kw, max_reacks=2, reack_window_s=600.0) as (fake, g, _):
        await g.command(10.0, 150.0)            # close to pos 70: blocked at 30
        assert await until(lambda: g.err_code == ERR_MOVE_BLOCKED)
        assert g.fault is None                  # a move error is not (yet) a fault
        assert fake.position() == pytest.approx(30.0)
        n_moves = len(fake.moves)
        await g.command(12.0, 150.0)            # re-ACK, then MOVE_POS: blocked again at once
        assert await until(lambda: len(fake.moves) == n_moves + 1)
        i = len(fake.commands) - 1 - fake.commands[::-1].index(CMD_MOVE_POS)
        assert fake.commands[i - 1] == CMD_ACK  # the ACK went out right before the move
        for _ in range(10):
            if g.fault is not None:
                break
            assert await until(lambda: g.err_code == ERR_MOVE_BLOCKED)
            with contextlib.suppress(DeviceError):
                await g.command(14.0, 150.0)
            await until(lambda: g.err_code == 0 or g.fault is not None, timeout=2.0)
        assert g.fault is not None and "re-ACKs" in g.fault
        assert g.reacks == 2
        with pytest.raises(DeviceError, match="ERR_MOVE_BLOCKED"):
            await g.command(20.0, 10.0)


@pytest.mark.realtime
async def test_stop_sends_stop() -> None:
    async with rig({"max_pos": 80.0, "max_vel": 5.0}) as (fake, g, _):
        await g.command(10.0, 5.0)
        assert await until(lambda: fake.moving)
        await g.stop()
        assert CMD_STOP in fake.commands
        assert not fake.moving


# ---------------------------------------------------------------------------
# A module that stops answering, corrupt frames, the wrong slave id
# ---------------------------------------------------------------------------


@pytest.mark.realtime
async def test_silence_makes_the_width_stale_without_crashing_then_recovers() -> None:
    async with rig(stale_after_s=0.3) as (fake, g, task):
        assert await until(lambda: g.link_up and g.is_fresh())
        fake.silent = True
        assert await until(lambda: not g.link_up)
        assert await until(lambda: not g.is_fresh())
        st = g.status()
        assert "not answering" in st.detail and st.dropped >= 3
        assert g.comm_errors >= 3 and not task.done()
        fake.silent = False
        assert await until(lambda: g.link_up and g.is_fresh())
        assert not task.done()


@pytest.mark.realtime
async def test_corrupt_crc_is_counted_and_dropped() -> None:
    async with rig() as (fake, g, task):
        await until(lambda: fake.pos_reads > 3)
        n = g.width.count
        fake.corrupt_next = 3
        assert await until(lambda: fake.corrupt_next == 0)
        assert await until(lambda: g.width.count > n + 5)
        assert g.comm_errors >= 1
        assert g.width.drop_reasons.get("no answer", 0) >= 1
        assert not task.done()


@pytest.mark.realtime
async def test_wrong_slave_id_fails_connect_with_a_hint() -> None:
    fake = await FakeBKS(slave=12).start()
    try:
        g = SchunkEGK(cfg_for(fake, slave=11, timeout_s=0.1), clock())
        with pytest.raises(DeviceError) as e:
            await g.connect()
        assert "slave 11" in str(e.value) and "slave id" in (e.value.hint or "")
        assert fake.requests == 0              # nobody on the line answered (or even heard) slave 11
    finally:
        await fake.stop()


async def test_missing_port_is_a_clear_error() -> None:
    g = SchunkEGK(SchunkConfig(port="/dev/ttyNO_SUCH_ADAPTER"), clock())
    with pytest.raises(DeviceError, match="no such port") as e:
        await g.connect()
    assert "plugged in" in (e.value.hint or "")


# ---------------------------------------------------------------------------
# probe() and the registry
# ---------------------------------------------------------------------------


def config_with(gripper: SchunkConfig) -> Config:
    cfg = Config()
    cfg.rig.gripper = gripper
    return cfg


@pytest.mark.realtime
async def test_probe_reports_a_live_gripper() -> None:
    fake = await FakeBKS().start()
    try:
        st = await schunk_egk.probe(cfg_for(fake), clock(), timeout=5.0)
        assert st.connected and st.hint is None
        assert st.latency_s is not None and st.latency_s > 0 and st.rate_hz > 0
        assert "EGK_40_M_B" in st.detail
    finally:
        await fake.stop()


@pytest.mark.realtime
async def test_probe_returns_within_its_timeout_when_nothing_answers() -> None:
    fake = await FakeBKS().start()
    fake.silent = True
    try:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        st = await schunk_egk.probe(cfg_for(fake, timeout_s=0.5, retries=3), clock(), timeout=1.0)
        assert loop.time() - t0 < 1.0 + 0.5
        assert not st.connected and st.hint
    finally:
        await fake.stop()
    st = await schunk_egk.probe(SchunkConfig(port="/dev/ttyNO_SUCH_ADAPTER"), clock(), timeout=1.0)
    assert not st.connected and "plugged in" in st.hint


def test_registry_builds_the_driver() -> None:
    g = registry.spec("gripper", "schunk").build(config_with(SchunkConfig(port="socket://127.0.0.1:1")), clock())
    assert isinstance(g, SchunkEGK) and g.where.startswith("socket://")
