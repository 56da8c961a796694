"""A fake UR controller for ur_rtde 1.6.5: RTDE (30004), dashboard (29999) and the script port (30003).

ur_rtde's ports are fixed, so the fake listens on a random loopback address
(``127.x.y.z``: all of 127/8 is loopback on Linux) and the client connects to
that "host".  It answers what ``RTDEReceiveInterface`` and
``RTDEControlInterface`` need, at the wire level:

RTDE (``>HB`` header: uint16 size including the header, uint8 type):
  ``V`` protocol version -> accepted; ``v`` controller version (3.15.7: a CB3,
  125 Hz); ``O`` output recipe (frequency + names) -> recipe id and the types
  (by the RTDE type table below; an unknown name is ``NOT_FOUND``); ``I``
  input recipes -> ids and types; ``S``/``P`` start/pause; then ``U`` data
  packages at the recipe's frequency, and ``U`` packages *from* the client
  carrying the input registers.
Dashboard: a greeting line, then one answer line per command
  (``PolyscopeVersion``, ``is in remote control``, ``stop``, ...).
Script port: whatever arrives is the uploaded control script; from then on
  the "program is running" (robot_status_bits bit 1) and the script's
  handshake register ``output_int_register_0`` reads 1 (ready for a command).

The control script's side of ur_rtde's command handshake is simulated on the
registers: a command in ``input_int_register_0`` (MOVEJ 1, MOVEL 3, STOPL 33,
STOPJ 34, STOP_SCRIPT 255, ...) sets ``output_int_register_0`` to 2 (done);
NO_CMD (0) sets it back to 1.  moveL/moveJ interpolate the TCP pose / joints
toward the target at the commanded speed; asynchronous moves report in
``output_int_register_2`` (the async status word: bit 15 running, bits 24-30
operation id, bits 0-14 progress).  ``hang_commands`` makes the "script" take
commands but never finish them -- ur_rtde's call then blocks (holding the GIL
of whoever called it), which is the hang the driver must survive.
"""

from __future__ import annotations

import contextlib
import math
import random
import socket
import struct
import threading
import time
from dataclasses import dataclass

V, v_, M, U, O, I, S, P = 86, 118, 77, 85, 79, 73, 83, 80
NO_CMD, MOVEJ, MOVEL, STOPL, STOPJ, STOP_SCRIPT = 0, 1, 3, 33, 34, 255

_VEC6D = {
    "target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q", "actual_qd",
    "actual_current", "joint_control_output", "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force",
    "target_TCP_pose", "target_TCP_speed", "joint_temperatures", "actual_joint_voltage", "ft_raw_wrench",
    "payload_inertia", "actual_current_as_torque", "external_force_torque", "tcp_offset",
}
_VEC3D = {"actual_tool_accelerometer", "payload_cog", "elbow_position", "elbow_velocity"}
_UINT64 = {"actual_digital_input_bits", "actual_digital_output_bits"}
_UINT32 = {"robot_status_bits", "safety_status_bits", "runtime_state", "analog_io_types", "tool_mode",
           "tool_analog_input_types", "output_bit_registers0_to_31", "output_bit_registers32_to_63",
           "script_control_line", "euromap67_input_bits", "euromap67_output_bits"}
_INT32 = {"robot_mode", "safety_mode", "safety_status", "tool_output_voltage"}
_DOUBLE = {
    "timestamp", "actual_execution_time", "speed_scaling", "target_speed_fraction", "actual_momentum",
    "actual_main_voltage", "actual_robot_voltage", "actual_robot_current", "standard_analog_input0",
    "standard_analog_input1", "standard_analog_output0", "standard_analog_output1", "io_current",
    "tool_analog_input0", "tool_analog_input1", "tool_output_current", "tool_temperature", "tcp_force_scalar",
    "payload", "collision_detection_ratio",
}
_FORMATS = {"VECTOR6D": "6d", "VECTOR3D": "3d", "VECTOR6INT32": "6i", "UINT64": "Q", "UINT32": "I",
            "INT32": "i", "DOUBLE": "d", "BOOL": "?", "UINT8": "B"}


def rtde_type(name: str) -> str:
    """The RTDE type of a variable name, or NOT_FOUND."""
    if name.startswith(("output_int_register_", "input_int_register_")):
        return "INT32"
    if name.startswith(("output_double_register_", "input_double_register_")):
        return "DOUBLE"
    if name.startswith(("input_bit_register_", "output_bit_register_")):
        return "BOOL"
    for names, t in ((_VEC6D, "VECTOR6D"), (_VEC3D, "VECTOR3D"), (_UINT64, "UINT64"), (_UINT32, "UINT32"),
                     (_INT32, "INT32"), (_DOUBLE, "DOUBLE")):
        if name in names:
            return t
    if name == "joint_mode":
        return "VECTOR6INT32"
    return "NOT_FOUND"


def frame(kind: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), kind) + payload


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


@dataclass
class Motion:
    kind: str                   # "L" (TCP pose) or "J" (joints)
    start: list[float]
    target: list[float]
    t0: float
    duration: float

    def at(self, t: float) -> tuple[list[float], bool]:
        f = 1.0 if self.duration <= 0 else min(1.0, (t - self.t0) / self.duration)
        return [a + (b - a) * f for a, b in zip(self.start, self.target)], f >= 1.0


class FakeURController:
    """One simulated UR3 (CB3, PolyScope 3.15) on ``host``; start() before use, close() after."""

    def __init__(self, host: str | None = None) -> None:
        self.host = host or f"127.{random.randint(1, 254)}.{random.randint(0, 254)}.{random.randint(1, 254)}"
        self.version = (3, 15, 7, 106331)
        self.lock = threading.RLock()
        self.tcp = [0.30, -0.20, 0.25, 0.0, 3.1416, 0.0]
        self.q = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0]
        self.robot_mode = 7                 # RUNNING
        self.safety_mode = 1                # NORMAL
        self.status_bits = 0b1              # powered on, no program
        self.safety_bits = 0b1              # normal mode
        self.runtime_state = 1              # STOPPED
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.inputs: dict[str, float | int] = {}
        self.motion: Motion | None = None
        self._sync_done = False             # a synchronous move finishes -> output_int_register_0 = 2
        self._async_op = 0
        self._last_cmd = NO_CMD
        #: commands the "script" took: (type, inputs snapshot)
        self.commands: list[tuple[int, dict]] = []
        self.scripts: list[str] = []
        self.dashboard_lines: list[str] = []
        self.rtde_connections = 0
        self.output_recipes: list[list[str]] = []
        self.hang_commands = False
        self._socks: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()

    # -- lifecycle --------------------------------------------------------------

    def start(self) -> "FakeURController":
        for port, handler in ((30004, self._rtde), (29999, self._dashboard), (30003, self._script)):
            srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind((self.host, port))
            srv.listen(8)
            srv.settimeout(0.2)
            self._socks.append(srv)
            self._spawn(self._accept, srv, handler)
        return self

    def close(self) -> None:
        self._stop.set()
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()
        for t in self._threads:
            t.join(2.0)

    def __enter__(self) -> "FakeURController":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _spawn(self, fn, *args) -> None:
        t = threading.Thread(target=fn, args=args, daemon=True)
        self._threads.append(t)
        t.start()

    def _accept(self, srv: socket.socket, handler) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = srv.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError:
                return
            conn.settimeout(None)
            self._socks.append(conn)
            self._spawn(handler, conn)

    # -- the robot --------------------------------------------------------------------

    @property
    def program_running(self) -> bool:
        return bool(self.status_bits & 0b10)

    def _advance(self) -> None:
        """Move the simulated arm to 'now' (called under the lock)."""
        m = self.motion
        if m is None:
            return
        pos, done = m.at(time.monotonic())
        if m.kind == "L":
            self.tcp = pos
        else:
            self.q = pos
        if done:
            self.motion = None
            self.out_int[2] &= ~0x8000      # async operation finished
            if self._sync_done:
                self._sync_done = False
                self.out_int[0] = 2

    def _value(self, name: str):
        if name == "timestamp":
            return time.monotonic()
        if name == "actual_TCP_pose" or name == "target_TCP_pose":
            return self.tcp
        if name in ("actual_q", "target_q"):
            return self.q
        if name == "robot_mode":
            return self.robot_mode
        if name == "safety_mode":
            return self.safety_mode
        if name == "robot_status_bits":
            return self.status_bits
        if name == "safety_status_bits":
            return self.safety_bits
        if name == "runtime_state":
            return self.runtime_state
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        if name in ("speed_scaling", "target_speed_fraction"):
            return 1.0
        t = rtde_type(name)
        return {"VECTOR6D": [0.0] * 6, "VECTOR3D": [0.0] * 3, "VECTOR6INT32": [0] * 6}.get(t, 0)

    def _on_inputs(self, values: dict[str, float | int]) -> None:
        """The control script's view of new input registers (called under the lock)."""
        self.inputs.update(values)
        if "input_int_register_0" not in values:
            return
        cmd = int(values["input_int_register_0"])
        if cmd == self._last_cmd:
            return
        self._last_cmd = cmd
        if cmd == NO_CMD:
            if self.out_int[0] == 2:
                self.out_int[0] = 1
            return
        if not self.program_running:
            return
        self.commands.append((cmd, dict(self.inputs)))
        if cmd == STOP_SCRIPT:              # the controller stops the program, hung or not
            self.motion = None
            self.status_bits &= ~0b10
            self.runtime_state = 1
            self.out_int[0] = 0
            return
        if self.hang_commands:
            return                          # taken, never finished
        d = [float(self.inputs.get(f"input_double_register_{i}", 0.0)) for i in range(8)]
        asynchronous = int(self.inputs.get("input_int_register_1", 0)) == 1
        if cmd in (MOVEL, MOVEJ):
            self._advance()
            kind = "L" if cmd == MOVEL else "J"
            start = list(self.tcp if kind == "L" else self.q)
            target, speed = d[:6], max(d[6], 1e-3)
            dist = math.dist(start[:3], target[:3]) if kind == "L" else max(abs(a - b) for a, b in zip(start, target))
            self.motion = Motion(kind, start, target, time.monotonic(), dist / speed)
            self._async_op = (self._async_op + 1) & 0x7F
            if asynchronous:
                self.out_int[2] = (self._async_op << 24) | 0x8000
                self.out_int[0] = 2
            else:
                self._sync_done = True
        elif cmd in (STOPL, STOPJ):
            self._advance()
            self.motion = None
            self.out_int[2] &= ~0x8000
            self.out_int[0] = 2
        else:
            self.out_int[0] = 2

    # -- RTDE ---------------------------------------------------------------------------

    def _rtde(self, conn: socket.socket) -> None:
        self.rtde_connections += 1
        send_lock = threading.Lock()
        outputs: list[str] = []
        out_types: list[str] = []
        freq = [125.0]
        recipes: dict[int, tuple[list[str], list[str]]] = {}
        streaming = threading.Event()

        def send(data: bytes) -> None:
            with send_lock:
                conn.sendall(data)

        def stream() -> None:
            period = 1.0 / freq[0]
            next_t = time.monotonic()
            while not self._stop.is_set() and streaming.is_set():
                with self.lock:
                    self._advance()
                    payload = b"\x01" + b"".join(
                        struct.pack(">" + _FORMATS[t], *(self._value(n) if t.startswith("VECTOR") else [self._value(n)]))
                        for n, t in zip(outputs, out_types))
                try:
                    send(frame(U, payload))
                except OSError:
                    return
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))

        try:
            while not self._stop.is_set():
                head = _recv_exact(conn, 3)
                if head is None:
                    return
                size, kind = struct.unpack(">HB", head)
                body = _recv_exact(conn, size - 3) if size > 3 else b""
                if body is None:
                    return
                if kind == V:
                    send(frame(V, b"\x01"))
                elif kind == v_:
                    send(frame(v_, struct.pack(">IIII", *self.version)))
                elif kind == O:
                    freq[0] = struct.unpack(">d", body[:8])[0] or 125.0
                    outputs[:] = [n for n in body[8:].decode().split(",") if n]
                    out_types[:] = [rtde_type(n) for n in outputs]
                    self.output_recipes.append(list(outputs))
                    send(frame(O, b"\x01" + ",".join(out_types).encode()))
                elif kind == I:
                    names = [n for n in body.decode().split(",") if n]
                    types = [rtde_type(n) for n in names]
                    rid = len(recipes) + 1
                    recipes[rid] = (names, types)
                    send(frame(I, bytes([rid]) + ",".join(types).encode()))
                elif kind == S:
                    send(frame(S, b"\x01"))
                    if not streaming.is_set():
                        streaming.set()
                        self._spawn(stream)
                elif kind == P:
                    streaming.clear()
                    send(frame(P, b"\x01"))
                elif kind == U and body:
                    names, types = recipes.get(body[0], ([], []))
                    fmt = ">" + "".join(_FORMATS.get(t, "") for t in types)
                    if names and struct.calcsize(fmt) <= len(body) - 1:
                        vals = struct.unpack(fmt, body[1:1 + struct.calcsize(fmt)])
                        with self.lock:
                            self._on_inputs(dict(zip(names, vals)))
        except OSError:
            return
        finally:
            streaming.clear()
            with contextlib.suppress(OSError):
                conn.close()

    # -- dashboard and script ports -------------------------------------------------------

    def _dashboard(self, conn: socket.socket) -> None:
        answers = {
            "PolyscopeVersion": "URSoftware 3.15.7.106331 (Sep 23 2021)",
            "is in remote control": "true",
            "get serial number": "20185500571",
            "stop": "Stopped",
            "robotmode": "Robotmode: RUNNING",
            "safetystatus": "Safetystatus: NORMAL",
            "programState": "PLAYING rtde_control",
        }
        try:
            conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
            buf = b""
            while not self._stop.is_set():
                chunk = conn.recv(1024)
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    text = line.decode(errors="replace").strip()
                    self.dashboard_lines.append(text)
                    conn.sendall((answers.get(text, f"could not understand: '{text}'") + "\n").encode())
        except OSError:
            return
        finally:
            with contextlib.suppress(OSError):
                conn.close()

    def _script(self, conn: socket.socket) -> None:
        with self.lock:
            index = len(self.scripts)
            self.scripts.append("")
        try:
            while not self._stop.is_set():
                chunk = conn.recv(65536)
                if not chunk:
                    return
                with self.lock:
                    self.scripts[index] += chunk.decode(errors="replace")
                    self.status_bits |= 0b10        # the program is running
                    self.runtime_state = 2          # PLAYING
                    self.motion = None
                    self._last_cmd = NO_CMD
                    self.out_int[0] = 1             # ready for a command
        except OSError:
            return
        finally:
            with contextlib.suppress(OSError):
                conn.close()
