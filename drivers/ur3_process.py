"""The UR3 arm process: where ur_rtde runs, so that it can never freeze the control loop.

ur_rtde's blocking calls (the handshake, a synchronous move, waiting for the
control script) hold Python's GIL: in a thread they would stall every other
thread of the process, event loop included.  So :mod:`squeezelab.drivers.ur3`
starts this module's :func:`main` in a child process (multiprocessing,
*spawn* context: a fresh interpreter, no inherited locks or sockets) and talks
to it over one duplex pipe.  The parent bounds every request with a timeout
and kills and restarts this process when it hangs.

Messages are JSON (bytes) in both directions -- plain data only, never pickles:

parent -> child
    ``{"id": n, "op": "moveL" | "moveJ" | "stopL" | "stopJ" | "state", "args": [...]}``,
    ``{"op": "quit"}``
child -> parent
    ``{"ready": {...}}`` once both interfaces are connected, or ``{"fatal": "...", "kind": "..."}``;
    ``{"id": n, "ok": true, "result": ...}`` / ``{"id": n, "ok": false, "error": "..."}``;
    ``{"state": {...}}`` every ``1 / state_hz`` s between requests: TCP pose,
    joints, ``getAsyncOperationProgress()`` (< 0 = no asynchronous move running),
    robot/safety mode, stop flags, connection state.

Moves are sent with ``asynchronous=True`` -- the call returns once the robot's
control script took the command, and the parent follows the move through the
state reports.  This module imports only the standard library (and ur_rtde),
so the child starts fast.
"""

from __future__ import annotations

import json
import os
import time
from typing import Any, Callable


def _send(conn: Any, obj: dict) -> None:
    conn.send_bytes(json.dumps(obj).encode())


def _kind_of(message: str) -> str:
    m = message.lower()
    if "could not connect" in m or "connection refused" in m:
        return "unreachable"
    if "remote control" in m:
        return "remote"
    if "timeout" in m:
        return "timeout"
    return "other"


def main(conn: Any, host: str, settings_json: str) -> None:
    """Entry point of the arm process (``multiprocessing`` target)."""
    settings = json.loads(settings_json)
    if not settings.get("verbose"):
        # ur_rtde chats on std::cout ("Connected successfully ..."); errors go to std::cerr and stay visible.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        os.close(devnull)
    try:
        import rtde_control
        import rtde_receive
    except ModuleNotFoundError as e:
        _send(conn, {"fatal": f"missing Python module {e.name!r}", "kind": "missing"})
        return
    try:
        rr = rtde_receive.RTDEReceiveInterface(host)
        rc = rtde_control.RTDEControlInterface(host)
    except Exception as e:  # noqa: BLE001 - everything goes back to the parent as text
        _send(conn, {"fatal": f"{type(e).__name__}: {e}", "kind": _kind_of(str(e))})
        return

    def state() -> dict:
        return {
            "tcp": list(rr.getActualTCPPose()),
            "q": list(rr.getActualQ()),
            "progress": int(rc.getAsyncOperationProgress()),
            "connected": bool(rr.isConnected() and rc.isConnected()),
            "robot_mode": int(rr.getRobotMode()),
            "safety_mode": int(rr.getSafetyMode()),
            "protective_stop": bool(rr.isProtectiveStopped()),
            "emergency_stop": bool(rr.isEmergencyStopped()),
            "program_running": bool(rc.isProgramRunning()),
        }

    handlers: dict[str, Callable[..., Any]] = {
        "moveL": lambda pose, speed, acc: bool(rc.moveL(pose, speed, acc, True)),
        "moveJ": lambda q, speed, acc: bool(rc.moveJ(q, speed, acc, True)),
        "stopL": lambda acc: rc.stopL(acc) and None,
        "stopJ": lambda acc: rc.stopJ(acc) and None,
        "state": state,
    }
    _send(conn, {"ready": {"pid": os.getpid(), "state": state()}})
    period = 1.0 / float(settings.get("state_hz", 20.0))
    next_state = time.monotonic()
    last_reconnect = 0.0
    try:
        while True:
            if conn.poll(max(0.0, next_state - time.monotonic())):
                try:
                    msg = json.loads(conn.recv_bytes())
                except EOFError:
                    break
                op = msg.get("op")
                if op == "quit":
                    break
                try:
                    handler = handlers[op]
                    result = handler(*msg.get("args", []))
                    _send(conn, {"id": msg.get("id"), "ok": True, "result": result})
                except Exception as e:  # noqa: BLE001
                    _send(conn, {"id": msg.get("id"), "ok": False, "error": f"{type(e).__name__}: {e}"})
            now = time.monotonic()
            if now >= next_state:
                _send(conn, {"state": state()})
                next_state = now + period
                # The receive side does not reconnect by itself; only ask while it is really down.
                if not rr.isConnected() and now - last_reconnect > 1.0:
                    last_reconnect = now
                    try:
                        rr.reconnect()
                    except Exception:  # noqa: BLE001 - still down; the state says so
                        pass
    except (BrokenPipeError, EOFError, OSError):
        pass                    # the parent went away
    finally:
        try:
            rc.disconnect()
            rr.disconnect()
        except Exception:  # noqa: BLE001
            pass
