"""UR3 arm over ur-rtde 1.6.5, with ur_rtde kept in a child process.

(Over 400 lines on purpose: the parent side of the child process -- calls, timeouts, the
watchdog, restarts -- is one protocol and is kept whole.)

Why a child process: ur_rtde holds Python's GIL while it blocks -- the
RTDE/dashboard handshake has no timeout, a move waits for the robot's control
script -- and a thread does not help (the whole interpreter stalls).  So the
SDK runs in :mod:`squeezelab.drivers.ur3_process`, started with the *spawn*
context, and this module only exchanges small JSON messages with it over a
pipe: requests with ids (moveL, moveJ, stopL, stopJ, state) and, unasked,
state reports at ``state_hz`` (TCP pose, joints, async progress, stop flags).

Every request is bounded from here: ``command_timeout_s`` for one call,
``call_timeout_s`` for a whole move, ``connect_timeout_s`` for the start.  A
call that overruns means the child is stuck inside ur_rtde: it is killed
(SIGKILL -- it cannot be asked politely) and a fresh one is started in the
background; the caller gets a :class:`DeviceError` at once.  An idle child
that stops reporting for ``heartbeat_timeout_s`` is treated the same way by
:meth:`UR3Arm.run`.  The next call waits for the restarted child.  (On the
robot, the new child's ur_rtde finds the old control script still running,
stops it -- which halts any motion -- and uploads its own.)

A move (:meth:`UR3Arm.move`) names a pose of the config: ``joint_poses``
entries go with ``moveJ`` to joint targets, the other ``poses`` with ``moveL``
to TCP poses, both ``asynchronous=True``.  The move is done when
``getAsyncOperationProgress()`` is back below 0 *and* the arm is within
tolerance of the target; progress is reported as the fraction of the distance
covered.  A move that ends elsewhere (stopped, protective stop) or takes too
long raises :class:`DeviceError`.

Tests: ``tests/test_driver_ur3.py`` runs this driver -- child process, the
real ``RTDEReceiveInterface`` and ``RTDEControlInterface`` -- against a
wire-level fake controller (``tests/fakes/fake_rtde.py``: RTDE on 30004,
dashboard on 29999, script port 30003, and the control script's register
handshake), including a controller that never finishes a command (the hang).
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import itertools
import json
import logging
import math
import multiprocessing as mp
import struct
import threading
from typing import Any, Callable, Sequence

from squeezelab.clock import Clock
from squeezelab.devices import Arm, DeviceError, DeviceStatus, MissingExtra
from squeezelab.drivers.ur3_config import UR3Config

log = logging.getLogger(__name__)

_HINTS = {
    "unreachable": "is the robot on and reachable (ping it)? RTDE needs TCP ports 30004, 30003 and 29999",
    "remote": "switch the teach pendant to Remote Control",
    "timeout": "the robot did not start the control script: check the pendant (popups, protective stop)",
    "missing": "pip install 'squeezelab[ur]'",
}


def _sdk_missing() -> MissingExtra | None:
    for module in ("rtde_control", "rtde_receive"):
        if importlib.util.find_spec(module) is None:
            return MissingExtra("ur3", module, "ur")
    return None


def _pose_error(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """(position error in m, largest rotation-vector component error in rad)."""
    return math.dist(a[:3], b[:3]), max(abs(x - y) for x, y in zip(a[3:], b[3:]))


class UR3Arm(Arm):
    """The UR3 behind the :class:`~squeezelab.devices.Arm` interface (named poses)."""

    driver = "ur3"

    def __init__(self, cfg: UR3Config, clock: Clock) -> None:
        super().__init__(clock)
        if not cfg.host:
            raise DeviceError("rig.arm.host is not set: the UR3's IP address is needed to connect",
                              "fill in rig.arm.host in the rig config")
        self.cfg = cfg
        self._proc: Any = None
        self._conn: Any = None
        self._reader: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ids = itertools.count(1)
        self._pending: dict[int, asyncio.Future] = {}
        self._ready: asyncio.Future | None = None
        self._call_lock = asyncio.Lock()
        self._in_call: str | None = None
        self._restart_task: asyncio.Task | None = None
        self._last_kind = "L"
        #: the latest state report of the arm process, its number and arrival time
        self.state: dict[str, Any] | None = None
        self.state_seq = 0
        self.state_t: float | None = None
        self.restarts = 0
        self.last_problem: str | None = None

    @property
    def where(self) -> str:
        return f"{self.cfg.host}"

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def child_alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    # -- the child process ---------------------------------------------------------

    def _settings(self) -> str:
        return json.dumps({"state_hz": self.cfg.state_hz})

    async def _start_child(self) -> None:
        """Spawn the arm process and wait (bounded) for its ur_rtde handshake."""
        from squeezelab.drivers import ur3_process

        self._loop = asyncio.get_running_loop()
        ctx = mp.get_context("spawn")
        parent_conn, child_conn = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=ur3_process.main, args=(child_conn, self.cfg.host, self._settings()),
                           name="ur3-rtde", daemon=True)
        await asyncio.to_thread(proc.start)
        child_conn.close()
        self._proc, self._conn = proc, parent_conn
        self._ready = self._loop.create_future()
        self._reader = threading.Thread(target=self._read_pipe, args=(parent_conn, proc), name="ur3-pipe", daemon=True)
        self._reader.start()
        try:
            msg = await asyncio.wait_for(asyncio.shield(self._ready), self.cfg.connect_timeout_s)
        except asyncio.TimeoutError:
            await self._kill("no ur_rtde handshake")
            raise DeviceError(f"no answer from the UR3 at {self.cfg.host} within {self.cfg.connect_timeout_s:.0f} s",
                              _HINTS["unreachable"]) from None
        if "fatal" in msg:
            await self._kill(None)
            kind = msg.get("kind", "other")
            raise DeviceError(f"UR3 at {self.cfg.host}: {msg['fatal']}", _HINTS.get(kind))
        self._on_state(msg["ready"]["state"])
        self.connected = True
        log.info("UR3 at %s: arm process %s ready", self.cfg.host, proc.pid)

    def _read_pipe(self, conn: Any, proc: Any) -> None:
        """Reader thread: forward every message to the event loop; report the end of the pipe."""
        loop = self._loop
        assert loop is not None
        while True:
            try:
                raw = conn.recv_bytes()
            except (EOFError, OSError):
                break
            try:
                msg = json.loads(raw)
            except ValueError:
                continue
            try:
                loop.call_soon_threadsafe(self._on_message, msg)
            except RuntimeError:        # the event loop is gone (shutdown)
                return
        try:
            loop.call_soon_threadsafe(self._on_child_gone, proc)
        except RuntimeError:
            pass

    def _on_message(self, msg: dict) -> None:
        if "state" in msg:
            self._on_state(msg["state"])
        elif "id" in msg:
            fut = self._pending.pop(msg["id"], None)
            if fut is not None and not fut.done():
                fut.set_result(msg)
        elif "ready" in msg or "fatal" in msg:
            if self._ready is not None and not self._ready.done():
                self._ready.set_result(msg)

    def _on_state(self, state: dict) -> None:
        self.state = state
        self.state_seq += 1
        self.state_t = self.clock.now()

    def _on_child_gone(self, proc: Any) -> None:
        if proc is not self._proc:
            return                      # an old child, already replaced
        err = DeviceError(f"the UR3 arm process ended (exit code {proc.exitcode})")
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(err)
        self._pending.clear()
        if self._ready is not None and not self._ready.done():
            self._ready.set_result({"fatal": "the arm process ended during the handshake", "kind": "other"})

    async def _kill(self, why: str | None) -> None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        self.connected = False
        if why:
            self.last_problem = why
            log.error("UR3: %s; killing arm process %s", why, proc.pid if proc else None)
        if proc is not None:
            if proc.is_alive():
                proc.kill()
            await asyncio.to_thread(proc.join, 5.0)
        if conn is not None:
            conn.close()
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(DeviceError(f"UR3 arm process killed: {why}"))
        self._pending.clear()

    def _schedule_restart(self) -> None:
        if self._restart_task is None or self._restart_task.done():
            self._restart_task = asyncio.get_running_loop().create_task(self._restart(), name="ur3-restart")

    async def _restart(self) -> None:
        self.restarts += 1
        log.warning("UR3: restarting the arm process (restart %d)", self.restarts)
        try:
            await self._start_child()
        except DeviceError as e:
            self.last_problem = f"restart failed: {e}"
            log.error("UR3: %s", self.last_problem)

    async def _ensure_child(self) -> None:
        if self._restart_task is not None and not self._restart_task.done():
            await asyncio.shield(self._restart_task)
        if not self.child_alive():
            await self._start_child()

    # -- requests ------------------------------------------------------------------------

    async def _call(self, op: str, *args: Any, timeout: float | None = None) -> Any:
        """One request to the arm process, bounded by ``timeout`` (default ``command_timeout_s``)."""
        limit = self.cfg.command_timeout_s if timeout is None else timeout
        async with self._call_lock:
            await self._ensure_child()
            loop = asyncio.get_running_loop()
            rid = next(self._ids)
            fut = loop.create_future()
            self._pending[rid] = fut
            self._in_call = op
            try:
                self._conn.send_bytes(json.dumps({"id": rid, "op": op, "args": list(args)}).encode())
                msg = await asyncio.wait_for(fut, limit)
            except asyncio.TimeoutError:
                self._pending.pop(rid, None)
                await self._kill(f"{op} did not return within {limit:.1f} s")
                self._schedule_restart()
                raise DeviceError(f"UR3 {op} hung for more than {limit:.1f} s; the arm process was killed and "
                                  "is being restarted", "check the pendant: protective stop, popup, paused program?"
                                  ) from None
            except (OSError, ValueError) as e:
                await self._kill(f"pipe to the arm process broke ({e})")
                self._schedule_restart()
                raise DeviceError(f"UR3 {op}: lost the arm process ({e})") from None
            finally:
                self._in_call = None
        if not msg.get("ok"):
            raise DeviceError(f"UR3 {op} failed: {msg.get('error')}")
        return msg.get("result")

    # -- the Arm interface ----------------------------------------------------------------

    def _target(self, pose: str) -> tuple[str, list[float]]:
        if pose in self.cfg.joint_poses:
            return "J", list(self.cfg.joint_poses[pose])
        if pose in self.cfg.poses:
            return "L", list(self.cfg.poses[pose])
        known = sorted(set(self.cfg.poses) | set(self.cfg.joint_poses))
        raise DeviceError(f"unknown arm pose {pose!r} (known: {', '.join(known)})")

    def _arrived(self, kind: str, target: list[float], state: dict) -> bool:
        if kind == "J":
            return max(abs(a - b) for a, b in zip(state["q"], target)) <= self.cfg.joint_tolerance_rad
        dp, dr = _pose_error(state["tcp"], target)
        return dp <= self.cfg.position_tolerance_m and dr <= self.cfg.rotation_tolerance_rad

    @staticmethod
    def _distance(kind: str, a: list[float], b: list[float]) -> float:
        if kind == "J":
            return max(abs(x - y) for x, y in zip(a, b))
        return math.dist(a[:3], b[:3]) + 0.1 * max(abs(x - y) for x, y in zip(a[3:], b[3:]))

    async def move(self, pose: str, progress: Callable[[float], None] | None = None) -> None:
        """Move to the named pose and return when there; DeviceError otherwise (bounded by ``call_timeout_s``)."""
        kind, target = self._target(pose)
        await self._ensure_child()
        state = self.state or await self._call("state")
        if self._arrived(kind, target, state):
            if progress is not None:
                progress(1.0)
            return
        start = list(state["q"] if kind == "J" else state["tcp"])
        total = max(self._distance(kind, start, target), 1e-9)
        t0 = self.clock.now()
        if kind == "J":
            ok = await self._call("moveJ", target, self.cfg.joint_speed, self.cfg.joint_acceleration)
        else:
            ok = await self._call("moveL", target, self.cfg.speed, self.cfg.acceleration)
        self._last_kind = kind
        if not ok:
            raise DeviceError(f"UR3 refused the move to {pose!r} (is the program running? protective stop? "
                              "target out of reach?)")
        seq = self.state_seq            # only reports sent after the command count
        t_cmd = self.clock.now()
        # "No asynchronous move running" before the arm was seen moving means stopped only after a grace
        # period: a controller may flag the move as running a little after it accepted the command.
        grace = max(0.3, 3.0 / self.cfg.state_hz)
        # The pose (RTDEReceiveInterface) and the progress (RTDEControlInterface) come over two RTDE
        # connections: "no move running" can arrive a package before the pose that shows the arm there
        # (seen in the fake lab: at 0.25 m/s an 8 ms package is 2 mm).  Stopped short only when it stays so.
        settle = max(0.1, 2.0 / self.cfg.state_hz)
        stopped_since: float | None = None
        running_seen = False
        best = 0.0
        while True:
            st = self.state
            if self.state_seq > seq and st is not None:
                if st["protective_stop"] or st["emergency_stop"]:
                    which = "protective" if st["protective_stop"] else "emergency"
                    raise DeviceError(f"UR3 {which} stop during the move to {pose!r}",
                                      "clear the stop on the pendant, then start again")
                current = st["q"] if kind == "J" else st["tcp"]
                frac = min(1.0, max(0.0, 1.0 - self._distance(kind, current, target) / total))
                if progress is not None and frac > best:
                    best = frac
                    progress(frac)
                if st["progress"] >= 0:
                    running_seen = True
                    stopped_since = None
                elif self._arrived(kind, target, st):
                    if progress is not None and best < 1.0:
                        progress(1.0)
                    return
                elif (running_seen or self.clock.now() - t_cmd > grace) and stopped_since is None:
                    stopped_since = self.clock.now()
                elif stopped_since is not None and self.clock.now() - stopped_since > settle:
                    raise DeviceError(f"UR3 stopped short of {pose!r} ({frac:.0%} of the way)",
                                      "was the move stopped on the pendant or by a safety limit?")
            if not self.child_alive():
                raise DeviceError(f"UR3 arm process lost during the move to {pose!r}: {self.last_problem}")
            if self.clock.now() - t0 > self.cfg.call_timeout_s:
                with contextlib.suppress(DeviceError):
                    await self.stop()
                raise DeviceError(f"UR3 move to {pose!r} took longer than {self.cfg.call_timeout_s:.0f} s; stopped")
            await self.clock.sleep(0.5 / self.cfg.state_hz)

    async def stop(self) -> None:
        """Decelerate to a stop (stopL or stopJ, matching the last move)."""
        await self._call("stopJ" if self._last_kind == "J" else "stopL", self.cfg.stop_acceleration)

    def tcp_pose(self) -> Sequence[float] | None:
        return list(self.state["tcp"]) if self.state else None

    # -- lifecycle ---------------------------------------------------------------------------

    async def connect(self) -> None:
        missing = _sdk_missing()
        if missing is not None:
            raise missing
        await self._start_child()

    async def run(self) -> None:
        """Watchdog: an idle arm process that stops reporting is killed and restarted."""
        period = min(0.5, self.cfg.heartbeat_timeout_s / 3)
        while True:
            await self.clock.sleep(period)
            restarting = self._restart_task is not None and not self._restart_task.done()
            if restarting or self._in_call is not None:
                continue
            if self.child_alive():
                silent = self.clock.now() - (self.state_t or self.clock.now())
                if silent > self.cfg.heartbeat_timeout_s:
                    await self._kill(f"no state report for {silent:.1f} s")
                    self._schedule_restart()
            elif self._proc is not None or self.connected:
                await self._kill("the arm process died")
                self._schedule_restart()

    async def disconnect(self) -> None:
        if self._restart_task is not None and not self._restart_task.done():
            self._restart_task.cancel()
        proc, conn = self._proc, self._conn
        if proc is not None and proc.is_alive() and conn is not None:
            try:
                conn.send_bytes(json.dumps({"op": "quit"}).encode())
            except OSError:
                pass
            await asyncio.to_thread(proc.join, 3.0)
        await self._kill(None)

    def health(self) -> str | None:
        """The arm holds the bottle: its process must be alive and reporting, the robot not stopped."""
        if not self.connected:
            return "not connected"
        if not self.child_alive():
            return "arm process not running (restarting)" if self._restart_task is not None else "arm process died"
        if self.state_t is None:
            return "no state report yet"
        limit = max(0.25, 3.0 / self.cfg.state_hz)
        age = self.clock.now() - self.state_t
        if age > limit and self._in_call is None:
            return f"no state report for {age:.2f} s (limit {limit:.2f} s): the arm process may hang"
        if self.state and self.state.get("protective_stop"):
            return "protective stop"
        return None

    def status(self) -> DeviceStatus:
        st = super().status()
        st.connected = self.connected and self.child_alive()
        if self.state_t is not None:
            st.age_s = self.clock.now() - self.state_t
        parts = []
        if self.state:
            parts.append(f"robot mode {self.state['robot_mode']}, safety mode {self.state['safety_mode']}")
            if not self.state["connected"]:
                parts.append("RTDE disconnected")
            if self.state["protective_stop"]:
                parts.append("PROTECTIVE STOP")
            if self.state["emergency_stop"]:
                parts.append("EMERGENCY STOP")
        if self.restarts:
            parts.append(f"{self.restarts} arm-process restarts")
        if self.last_problem:
            parts.append(f"last problem: {self.last_problem}")
        st.detail = "; ".join(parts)
        return st


async def probe(c: UR3Config, clock: Clock, timeout: float) -> DeviceStatus:
    """Speak the first RTDE messages (V, v) to the robot in Python, within ``timeout``; never raises.

    No ur_rtde here: its handshake cannot be bounded in time.  The answer
    gives the controller version; the connect time is the latency.
    """
    st = DeviceStatus(kind="arm", driver="ur3", where=c.host or "")
    if not c.host:
        st.hint = "rig.arm.host is not set: fill in the UR3's IP address"
        return st
    missing = _sdk_missing()

    async def read_frame(reader: asyncio.StreamReader, expect: int, size_ok: Callable[[int], bool]) -> bytes:
        size, kind = struct.unpack(">HB", await reader.readexactly(3))
        if kind != expect or not size_ok(size):
            raise DeviceError(f"answered {size} bytes of type {kind}, not an RTDE reply")
        return await reader.readexactly(size - 3)

    async def attempt() -> None:
        t0 = clock.wall()
        reader, writer = await asyncio.open_connection(c.host, 30004)
        latency = clock.wall() - t0
        try:
            writer.write(struct.pack(">HBH", 5, 86, 2))             # V: protocol version 2
            await writer.drain()
            body = await read_frame(reader, 86, lambda n: n == 4)
            if body[0] != 1:
                raise DeviceError("the robot refused RTDE protocol version 2")
            writer.write(struct.pack(">HB", 3, 118))                # v: controller version
            await writer.drain()
            body = await read_frame(reader, 118, lambda n: n == 19)
            major, minor, bugfix, build = struct.unpack(">IIII", body[:16])
            st.connected = True
            st.latency_s = latency
            st.rate_hz = 125.0 if major <= 3 else 500.0
            st.detail = f"controller {major}.{minor}.{bugfix}.{build} ({'CB3' if major <= 3 else 'e-Series'})"
        finally:
            writer.close()

    try:
        await asyncio.wait_for(attempt(), timeout)
    except asyncio.TimeoutError:
        st.hint = f"no answer from {c.host} within {timeout:.1f} s: is the robot on and the IP right (ping it)?"
    except ConnectionRefusedError:
        st.hint = f"{c.host} refuses port 30004: is it a UR controller, powered on, with RTDE enabled?"
    except OSError as e:
        st.hint = f"cannot reach {c.host} ({e.strerror or e}): check the network cable and the IP"
    except DeviceError as e:
        st.detail = str(e)
        st.hint = f"{c.host}:30004 answered, but not as a UR controller: is this the robot's IP?"
    except asyncio.IncompleteReadError:
        st.hint = f"{c.host}:30004 closed the connection mid-answer: is this the robot's IP?"
    if missing is not None:
        st.hint = (st.hint + "; " if st.hint else "") + f"{missing} ({missing.hint})"
    return st
