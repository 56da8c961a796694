"""The UR3 driver against a wire-level fake UR controller, through its arm process.

What runs for real: the driver, its spawned arm process, and inside that
process ur_rtde 1.6.5's ``RTDEReceiveInterface`` and ``RTDEControlInterface``
-- connecting over TCP to ``tests/fakes/fake_rtde.py`` on a random loopback
address (ur_rtde's ports 30004/30003/29999 are fixed; all of 127/8 is local).
The fake answers the RTDE handshake and recipes, streams data packages,
accepts the uploaded control script and plays the script's side of ur_rtde's
command-register handshake, moving a simulated arm.  So these tests exercise
the real control path across the process boundary -- no Python stub of
ur_rtde anywhere.

The hang tests make the fake controller take a command and never finish it
(ur_rtde then blocks inside moveL, GIL held), and freeze an idle arm process
with SIGSTOP; the driver must kill and restart the child either way.
"""

from __future__ import annotations

import asyncio
import errno
import os
import random
import signal
import socket
import time
from typing import Iterator

import pytest

from fakes.fake_rtde import MOVEJ, MOVEL, STOPL, FakeURController
from squeezelab.clock import RealtimeClock
from squeezelab import registry
from squeezelab.config import Config
from squeezelab.drivers.ur3_config import UR3Config
from squeezelab.devices import DeviceError
from squeezelab.drivers import ur3
from squeezelab.drivers.ur3 import UR3Arm

HOME = [0.30, -0.20, 0.25, 0.0, 3.1416, 0.0]
GRASP = [0.30, -0.20, 0.15, 0.0, 3.1416, 0.0]
ABOVE = [0.35, -0.10, 0.25, 0.0, 3.1416, 0.0]
UPRIGHT_Q = [0.2, -1.4, 1.5, -1.6, -1.5, 0.3]


def clock() -> RealtimeClock:
    return RealtimeClock(switch_interval_s=None)


@pytest.fixture
def fake() -> Iterator[FakeURController]:
    for _ in range(5):
        try:
            ctl = FakeURController().start()
            break
        except OSError as e:            # that random loopback address is taken: pick another
            if e.errno != errno.EADDRINUSE:
                raise
    else:
        pytest.fail("no free loopback address for the fake UR controller")
    try:
        yield ctl
    finally:
        ctl.close()


def arm_cfg(host: str, **over: object) -> UR3Config:
    base = dict(
        host=host, speed=0.1, acceleration=1.2, command_timeout_s=3.0, connect_timeout_s=20.0, call_timeout_s=20.0,
        heartbeat_timeout_s=1.5, state_hz=20.0,
        poses={"holder": HOME, "grasp": GRASP, "above_scale": ABOVE, "inverted": ABOVE, "upright": ABOVE},
        joint_poses={"upright": UPRIGHT_Q},
    )
    base.update(over)
    return UR3Config(**base)


async def until(cond, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            return False
        await asyncio.sleep(0.02)
    return True


@pytest.mark.realtime
async def test_connect_receives_the_real_rtde_state_in_a_child_process(fake: FakeURController) -> None:
    arm = UR3Arm(arm_cfg(fake.host), clock())
    await arm.connect()
    try:
        assert arm.pid is not None and arm.pid != os.getpid()
        assert arm.tcp_pose() == pytest.approx(HOME)
        assert arm.state["q"] == pytest.approx(fake.q)
        # both ur_rtde interfaces went through the handshake: the receive recipe and the control script
        assert any("actual_TCP_pose" in r for r in fake.output_recipes)
        assert any("output_int_register_0" in r for r in fake.output_recipes)
        assert any("def rtde_control" in s for s in fake.scripts)
        fake.tcp = list(ABOVE)                           # the robot moved (e.g. on the pendant)
        assert await until(lambda: arm.tcp_pose() == pytest.approx(ABOVE))
        st = arm.status()
        assert st.connected and "robot mode 7" in st.detail
    finally:
        await arm.disconnect()
    assert not arm.child_alive()


@pytest.mark.realtime
async def test_move_l_to_a_pose_with_progress(fake: FakeURController) -> None:
    arm = UR3Arm(arm_cfg(fake.host), clock())
    await arm.connect()
    try:
        seen: list[float] = []
        await arm.move("grasp", progress=seen.append)
        assert fake.tcp == pytest.approx(GRASP, abs=1e-9)
        cmd, inputs = [c for c in fake.commands if c[0] == MOVEL][-1]
        sent = [inputs[f"input_double_register_{i}"] for i in range(8)]
        assert sent == pytest.approx(GRASP + [0.1, 1.2])                # pose, speed, acceleration
        assert inputs["input_int_register_1"] == 1                       # asynchronous
        assert seen[-1] == 1.0 and seen == sorted(seen)
        assert any(0.0 < p < 1.0 for p in seen)                          # 0.1 m at 0.1 m/s: reports on the way
        n = len(fake.commands)
        await arm.move("grasp")                                          # already there: nothing sent
        assert len(fake.commands) == n
    finally:
        await arm.disconnect()


@pytest.mark.realtime
async def test_move_j_to_a_joint_pose(fake: FakeURController) -> None:
    arm = UR3Arm(arm_cfg(fake.host, joint_speed=2.0), clock())
    await arm.connect()
    try:
        await arm.move("upright")
        assert fake.q == pytest.approx(UPRIGHT_Q, abs=1e-9)
        assert [c for c, _ in fake.commands][-1] == MOVEJ
        with pytest.raises(DeviceError, match="unknown arm pose 'nowhere'"):
            await arm.move("nowhere")
    finally:
        await arm.disconnect()


@pytest.mark.realtime
async def test_stop_ends_a_move_short_of_its_pose(fake: FakeURController) -> None:
    arm = UR3Arm(arm_cfg(fake.host, speed=0.02), clock())             # 0.1 m at 2 cm/s: 5 s
    await arm.connect()
    try:
        move = asyncio.create_task(arm.move("grasp"))
        assert await until(lambda: fake.motion is not None)
        await arm.stop()
        with pytest.raises(DeviceError, match="stopped short of 'grasp'"):
            await move
        assert STOPL in [c for c, _ in fake.commands]
        assert fake.motion is None and fake.tcp[2] > GRASP[2] + 0.01
    finally:
        await arm.disconnect()


@pytest.mark.realtime
async def test_a_protective_stop_during_a_move_is_an_error(fake: FakeURController) -> None:
    arm = UR3Arm(arm_cfg(fake.host, speed=0.02), clock())
    await arm.connect()
    try:
        move = asyncio.create_task(arm.move("grasp"))
        assert await until(lambda: fake.motion is not None)
        with fake.lock:
            fake.motion = None
            fake.safety_bits |= 0b100                # safety_status_bits bit 2: protective stop
        with pytest.raises(DeviceError, match="protective stop during the move to 'grasp'"):
            await move
        assert "PROTECTIVE STOP" in arm.status().detail
    finally:
        await arm.disconnect()


@pytest.mark.realtime
@pytest.mark.timeout(60)          # 6 s
async def test_a_hung_call_kills_and_restarts_the_arm_process(fake: FakeURController) -> None:
    arm = UR3Arm(arm_cfg(fake.host, command_timeout_s=2.0), clock())
    await arm.connect()
    try:
        first = arm._proc
        fake.hang_commands = True                    # the controller takes moveL and never finishes it
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with pytest.raises(DeviceError, match="moveL hung"):
            await arm.move("grasp")
        assert loop.time() - t0 < 2.0 + 3.0         # bounded by command_timeout_s, not ur_rtde's 300 s
        assert not first.is_alive() and first.exitcode == -signal.SIGKILL
        fake.hang_commands = False
        await arm.move("grasp")                      # waits for the restarted process, then moves
        assert arm.restarts == 1 and arm.pid != first.pid and arm.child_alive()
        assert fake.tcp == pytest.approx(GRASP, abs=1e-9)
        assert "moveL did not return" in arm.status().detail
    finally:
        await arm.disconnect()


@pytest.mark.realtime
@pytest.mark.timeout(60)          # 5 s
async def test_a_frozen_idle_arm_process_is_replaced_by_the_watchdog(fake: FakeURController) -> None:
    arm = UR3Arm(arm_cfg(fake.host), clock())
    await arm.connect()
    watchdog = asyncio.create_task(arm.run())
    try:
        old = arm.pid
        os.kill(old, signal.SIGSTOP)                 # frozen: alive, but silent
        assert await until(lambda: arm.restarts == 1 and arm.child_alive() and arm.pid != old)
        assert await until(lambda: arm.state_t is not None and arm.clock.now() - arm.state_t < 1.0)
        await arm.move("above_scale")
        assert fake.tcp == pytest.approx(ABOVE, abs=1e-9)
        assert not watchdog.done()
    finally:
        watchdog.cancel()
        await arm.disconnect()


@pytest.mark.realtime
async def test_no_controller_at_the_address_is_a_clear_error() -> None:
    arm = UR3Arm(arm_cfg("127.3.2.1"), clock())      # nothing listens there: refused at once
    with pytest.raises(DeviceError) as e:
        await arm.connect()
    assert "127.3.2.1" in str(e.value) and "reachable" in (e.value.hint or "")
    assert not arm.child_alive()


def config_with(arm: UR3Config) -> Config:
    cfg = Config()
    cfg.rig.arm = arm
    return cfg


@pytest.mark.realtime
async def test_probe(fake: FakeURController) -> None:
    st = await ur3.probe(arm_cfg(fake.host), clock(), timeout=3.0)
    assert st.connected and st.hint is None and st.latency_s is not None
    assert st.detail == "controller 3.15.7.106331 (CB3)" and st.rate_hz == 125.0
    st = await ur3.probe(arm_cfg("127.3.2.1"), clock(), timeout=3.0)
    assert not st.connected and "refuses port 30004" in st.hint


def _loopback_listener(backlog: int) -> socket.socket:
    """A listening socket on port 30004 of a random loopback address (never off the machine)."""
    for _ in range(20):
        host = f"127.{random.randint(1, 254)}.{random.randint(0, 254)}.{random.randint(1, 254)}"
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.bind((host, 30004))
        except OSError:
            s.close()
            continue
        s.listen(backlog)
        return s
    pytest.fail("no free loopback address")


@pytest.mark.realtime
async def test_probe_times_out_on_a_silent_host() -> None:
    """The 'host does not answer' path: a loopback stand-in that accepts and never answers,
    and one whose accept queue is full so that the connection itself never completes
    (what a blackholed address does) -- both bounded by the timeout, nothing leaves the machine."""
    silent = _loopback_listener(8)
    full = _loopback_listener(0)
    filler = [socket.create_connection(full.getsockname(), timeout=1.0)]      # fills the queue of 1
    try:
        for listener in (silent, full):
            host = listener.getsockname()[0]
            t0 = time.monotonic()
            st = await ur3.probe(arm_cfg(host), clock(), timeout=1.0)
            assert time.monotonic() - t0 < 1.5
            assert not st.connected and st.hint and f"no answer from {host} within 1.0 s" in st.hint
    finally:
        for s in (silent, full, *filler):
            s.close()


async def test_probe_without_a_host_contacts_nothing() -> None:
    cfg = config_with(UR3Config())
    assert cfg.rig.arm.host is None and cfg.rig.unset_settings() == ["rig.arm.host"]
    st = await ur3.probe(cfg.rig.arm, clock(), timeout=1.0)
    assert not st.connected and "rig.arm.host is not set" in st.hint
    with pytest.raises(DeviceError, match="rig.arm.host is not set"):
        UR3Arm(UR3Config(), clock())


def test_registry_builds_the_driver() -> None:
    arm = registry.spec("arm", "ur3").build(config_with(arm_cfg("127.0.0.1")), clock())
    assert isinstance(arm, UR3Arm) and arm.where == "127.0.0.1" and not arm.child_alive()
