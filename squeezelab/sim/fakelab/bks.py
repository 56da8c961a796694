"""A fake SCHUNK BKS gripper (EGK 40) on Modbus RTU, for the driver's wire-level tests.

What is real here: a pymodbus server that speaks Modbus RTU frames (CRC and
all) holds the BKS parameter map -- each parameter is a holding-register range
at ``instance - 1``, and every value travels as its little-endian bytes in
big-endian registers (so 12.5 mm is ``[0x0000, 0x4841]`` and the command code
0xB0 is the register ``0xB000``).  Addresses outside the map answer with an
ILLEGAL ADDRESS exception, as a real module does.

What is simulated: the jaws.  ``MOVE_POS`` starts a move from ``actual_pos``
toward ``set_pos`` at ``set_vel`` (capped at ``max_vel``); the position is
computed from the time since the move began whenever it is read.  Errors
(``err_code``) stop the jaws and make the module ignore moves until an ACK.
The keep-alive watchdog raises ERR_COMM_LOST when requests stop for longer
than ``comm_timeout_s``.

Between the driver and the server sits a small TCP relay -- the "cable".  It
can go silent (the module stops answering), corrupt a response's CRC, and
drops frames addressed to another slave id (on RS-485 nobody answers those).
Connect the driver to :attr:`FakeBKS.url` (``socket://127.0.0.1:PORT``), which
pyserial, and so pymodbus's serial client, opens like a serial port.
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
import time
from collections import deque
from dataclasses import dataclass, field

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

# Instances (register address + 1) and sizes in registers.
COMMAND_CODE = 0x0100
ERR_CODE = 0x0118
WRN_CODE = 0x0120
SET_POS = 0x0200
SET_VEL = 0x0208
SET_FORCE = 0x0220
GRP_DIR = 0x0228
ACTUAL_POS = 0x0230
ACTUAL_VEL = 0x0238
MIN_POS = 0x0600
MAX_POS = 0x0608
MAX_VEL = 0x0630
MODULE_TYPE = 0x0500
SW_VERSION_TXT = 0x1118

PARAMETERS: dict[int, int] = {
    0x0040: 8,          # plc_sync_input, 16 bytes
    0x0048: 8,          # plc_sync_output, 16 bytes
    COMMAND_CODE: 1,    # UINT16
    ERR_CODE: 1,        # enum (1 byte, padded to a register)
    WRN_CODE: 1,
    SET_POS: 2,         # float32
    SET_VEL: 2,
    SET_FORCE: 2,
    GRP_DIR: 1,         # bool
    ACTUAL_POS: 2,
    ACTUAL_VEL: 2,
    0x0240: 2,          # actual_cur
    MODULE_TYPE: 1,     # enum
    0x0540: 2,          # wp_release_delta
    MIN_POS: 2,
    MAX_POS: 2,
    MAX_VEL: 2,
    0x0650: 2,          # max_grp_vel
    SW_VERSION_TXT: 6,  # 12 characters
}

CMD_ACK = 0x8B
CMD_FAST_STOP = 0x90
CMD_STOP = 0x91
CMD_MOVE_POS = 0xB0

ERR_NONE = 0x00
ERR_FAST_STOP = 0xD9
ERR_COMM_LOST = 0xEF
ERR_MOVE_BLOCKED = 0xF4


def regs_of(data: bytes) -> list[int]:
    """Bytes in order, two to a big-endian register (odd lengths padded with 0)."""
    if len(data) % 2:
        data += b"\x00"
    return [(data[i] << 8) | data[i + 1] for i in range(0, len(data), 2)]


def bytes_of(regs: list[int]) -> bytes:
    return b"".join(bytes([(r >> 8) & 0xFF, r & 0xFF]) for r in regs)


@dataclass
class Move:
    t0: float
    start: float
    target: float
    vel: float

    def position(self, t: float) -> tuple[float, bool]:
        """(position at ``t``, finished?)"""
        dist = self.target - self.start
        travelled = self.vel * max(0.0, t - self.t0)
        if travelled >= abs(dist):
            return self.target, True
        return self.start + travelled * (1 if dist > 0 else -1), False


@dataclass
class FakeBKS:
    """One simulated EGK 40 module on one RS-485 line."""

    slave: int = 12
    min_pos: float = 0.0
    max_pos: float = 82.9
    max_vel: float = 55.0
    start_pos: float = 0.0
    module_type: int = 18           # EGK_40_M_B
    sw_version: str = "5.2.0.81452"
    comm_timeout_s: float | None = None
    #: a move toward larger positions (closing) stops here with ERR_MOVE_BLOCKED (an object between the jaws)
    block_at: float | None = None
    #: errors ACK cannot clear (a hardware fault)
    sticky_error: bool = False

    # -- observable state ----------------------------------------------------
    err_code: int = ERR_NONE
    commands: list[int] = field(default_factory=list)
    moves: list[tuple[float, float]] = field(default_factory=list)   # (target, vel) of each executed MOVE_POS
    pos_reads: int = 0
    requests: int = 0
    comm_losses: int = 0
    #: the cable: True drops every byte both ways
    silent: bool = False
    #: corrupt the CRC of this many next responses
    corrupt_next: int = 0

    def __post_init__(self) -> None:
        self._pos = self.start_pos
        self._move: Move | None = None
        self._last_request: float | None = None
        self._regs: list[int] | None = None
        self._start_addr = 0
        self._server: ModbusTcpServer | None = None
        self._relay: asyncio.base_events.Server | None = None
        self._pumps: set[asyncio.Task] = set()
        self.port = 0
        #: every actual_pos served to a read (mm), in order (the fake lab's test compares the trial with it)
        self.served: deque[float] = deque(maxlen=500_000)

    # -- the jaws -----------------------------------------------------------------

    def position(self) -> float:
        """Where the jaws are now (mm, 0 = open)."""
        if self._move is not None:
            pos, done = self._move.position(time.monotonic())
            if self.block_at is not None and self._move.target > self._move.start and pos >= self.block_at:
                pos, done = self.block_at, True
                self._fault(ERR_MOVE_BLOCKED)
            self._pos = pos
            if done:
                self._move = None
        return self._pos

    def peek(self) -> float:
        """Where the jaws are now (mm, 0 = open), changing nothing: safe to call from another
        thread than the server's (the fake lab's world reads it)."""
        m = self._move
        if m is None:
            return self._pos
        pos, _ = m.position(time.monotonic())
        if self.block_at is not None and m.target > m.start:
            pos = min(pos, self.block_at)
        return pos

    def _fault(self, code: int) -> None:
        self._freeze()
        self.err_code = code

    def _freeze(self) -> None:
        if self._move is not None:
            self._pos, _ = self._move.position(time.monotonic())
            self._move = None

    def inject_error(self, code: int) -> None:
        """The module reports ``code`` from now on (until an ACK clears it)."""
        self._fault(code)

    @property
    def moving(self) -> bool:
        self.position()
        return self._move is not None

    # -- registers --------------------------------------------------------------

    def _get(self, instance: int, n: int) -> list[int]:
        assert self._regs is not None
        i = instance - 1 - self._start_addr
        return self._regs[i:i + n]

    def _put(self, instance: int, values: list[int]) -> None:
        assert self._regs is not None
        i = instance - 1 - self._start_addr
        self._regs[i:i + len(values)] = values

    def _get_float(self, instance: int) -> float:
        return struct.unpack("<f", bytes_of(self._get(instance, 2)))[0]

    def _put_float(self, instance: int, x: float) -> None:
        self._put(instance, regs_of(struct.pack("<f", x)))

    def _refresh(self) -> None:
        """Write the live values into the register image before a read."""
        pos = self.position()
        self._put_float(ACTUAL_POS, pos)
        self.served.append(pos)
        self._put_float(ACTUAL_VEL, self._move.vel if self._move is not None else 0.0)
        self._put(ERR_CODE, regs_of(bytes([self.err_code])))

    def _command(self, code: int) -> None:
        self.commands.append(code)
        if code == CMD_ACK:
            if not self.sticky_error:
                self.err_code = ERR_NONE
        elif code == CMD_STOP:
            self._freeze()
        elif code == CMD_FAST_STOP:
            self._fault(ERR_FAST_STOP)
        elif code == CMD_MOVE_POS:
            if self.err_code != ERR_NONE:
                return                  # a module in error ignores moves until acknowledged
            target = min(max(self._get_float(SET_POS), self.min_pos), self.max_pos)
            vel = min(max(self._get_float(SET_VEL), 0.1), self.max_vel)
            self.moves.append((target, vel))
            self._move = Move(time.monotonic(), self.position(), target, vel)

    async def _action(
        self, function_code: int, start_address: int, address: int, count: int,
        registers: list[int], set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if self._regs is None:
            self._regs, self._start_addr = registers, start_address
            self._init_registers()
        now = time.monotonic()
        if set_values is None and function_code in (6, 16):
            return None                 # pymodbus reads back what it just wrote: not a new request
        self.requests += 1
        if (self.comm_timeout_s is not None and self._last_request is not None
                and now - self._last_request > self.comm_timeout_s):
            self.comm_losses += 1
            self._fault(ERR_COMM_LOST)
        self._last_request = now
        first = address + 1             # back to instance numbers
        if set_values is None:
            if first <= ACTUAL_POS < first + count:
                self.pos_reads += 1
            self._refresh()
            return None
        if first == COMMAND_CODE:
            code = struct.unpack("<H", bytes_of([int(set_values[0])]))[0]
            self._command(code)
        return None

    def _init_registers(self) -> None:
        self._put_float(MIN_POS, self.min_pos)
        self._put_float(MAX_POS, self.max_pos)
        self._put_float(MAX_VEL, self.max_vel)
        self._put_float(0x0650, self.max_vel)
        self._put(MODULE_TYPE, regs_of(bytes([self.module_type])))
        text = self.sw_version.encode("ascii")[:12].ljust(12, b"\x00")
        self._put(SW_VERSION_TXT, regs_of(text))
        self._refresh()

    # -- serving --------------------------------------------------------------

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    async def start(self) -> "FakeBKS":
        simdata = [SimData(address=inst - 1, count=n, values=0, datatype=DataType.REGISTERS)
                   for inst, n in sorted(PARAMETERS.items())]
        device = SimDevice(id=self.slave, simdata=simdata, action=self._action)
        self._server = ModbusTcpServer(device, framer=FramerType.RTU, address=("127.0.0.1", 0))
        await self._server.serve_forever(background=True)
        inner_port = self._server.transport.sockets[0].getsockname()[1]

        async def relay(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            up_r, up_w = await asyncio.open_connection("127.0.0.1", inner_port)

            async def pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter, to_device: bool) -> None:
                with contextlib.suppress(ConnectionError, asyncio.CancelledError):
                    while data := await src.read(4096):
                        if self.silent:
                            continue
                        if to_device and data[0] != self.slave:
                            continue        # another slave id: nobody on this line answers
                        if not to_device and self.corrupt_next > 0:
                            self.corrupt_next -= 1
                            data = data[:-1] + bytes([data[-1] ^ 0x5A])
                        dst.write(data)
                        await dst.drain()
                with contextlib.suppress(Exception):
                    dst.close()

            tasks = [asyncio.ensure_future(pump(reader, up_w, True)), asyncio.ensure_future(pump(up_r, writer, False))]
            self._pumps.update(tasks)
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in tasks:
                t.cancel()
            self._pumps.difference_update(tasks)

        self._relay = await asyncio.start_server(relay, "127.0.0.1", 0)
        self.port = self._relay.sockets[0].getsockname()[1]
        return self

    async def stop(self) -> None:
        for t in list(self._pumps):
            t.cancel()
        if self._relay is not None:
            self._relay.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._relay.wait_closed(), 2.0)
        if self._server is not None:
            await self._server.shutdown()
