"""A fake Dynamixel protocol-2.0 bus on a pty pair, for the Gello trigger's wire-level tests.

The driver (through dynamixel-sdk's ``PortHandler``) opens the pty's slave
side, :attr:`FakeDynamixelBus.port`, like a U2D2; a thread here serves the
master side byte by byte:

* instruction packets ``FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS | CRC_L CRC_H``,
  found in the byte stream (garbage before a header is skipped);
* the CRC is CRC-16 with polynomial 0x8005 (init 0, MSB first -- ROBOTIS'
  "CRC-16-IBM" variant), computed here bit by bit, independently of the SDK's
  table; a packet with a bad CRC is not answered, as a real servo does;
* byte stuffing: ``FF FF FD`` inside the payload is followed by an extra
  ``FD`` on the wire (and removed on receipt);
* PING, READ, WRITE and SYNC_READ, answered with status packets
  (``INST = 0x55``, an error byte, then the data);
* faults on demand: an error byte in the status packets, corrupted status
  packets (bad CRC), a bus that stops answering (``silent``).

Each servo has a 256-byte control table (XL330-M288-T layout for what the
trigger uses: Model Number @0, Firmware Version @6, ID @7, Baud Rate @8,
Present Position @132, 4 bytes signed, 4096 counts per turn).
"""

from __future__ import annotations

import os
import select
import struct
import threading
import tty
from dataclasses import dataclass, field

HEADER = b"\xff\xff\xfd\x00"
INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_SYNC_READ = 0x82
INST_STATUS = 0x55
BROADCAST_ID = 0xFE
PRESENT_POSITION = 132
MODEL_XL330_M288 = 1200


def crc16(data: bytes) -> int:
    """CRC-16, poly 0x8005, init 0, no reflection (the Dynamixel 2.0 packet CRC)."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def stuff(payload: bytes) -> bytes:
    """Insert FD after every FF FF FD (the payload follows the 7 header bytes, which end in LEN_H)."""
    out = bytearray()
    for b in payload:
        out.append(b)
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(payload: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(payload):
        out.append(payload[i])
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd" and i + 1 < len(payload) and payload[i + 1] == 0xFD:
            i += 1                      # drop the stuffed FD
        i += 1
    return bytes(out)


def packet(dxl_id: int, inst: int, params: bytes) -> bytes:
    """A complete protocol-2.0 packet (stuffed, with CRC)."""
    body = stuff(bytes([inst]) + params)
    head = HEADER + bytes([dxl_id]) + struct.pack("<H", len(body) + 2)
    raw = head + body
    return raw + struct.pack("<H", crc16(raw))


@dataclass
class FakeServo:
    dxl_id: int
    model: int = MODEL_XL330_M288
    firmware: int = 52
    table: bytearray = field(default_factory=lambda: bytearray(256))
    #: error byte of every status packet (bit 7 = hardware alert; 1..7 = instruction errors)
    error: int = 0

    def __post_init__(self) -> None:
        self.table[0:2] = struct.pack("<H", self.model)
        self.table[6] = self.firmware
        self.table[7] = self.dxl_id
        self.table[8] = 1                   # 57600 baud

    @property
    def position(self) -> int:
        return struct.unpack_from("<i", self.table, PRESENT_POSITION)[0]

    @position.setter
    def position(self, counts: int) -> None:
        struct.pack_into("<i", self.table, PRESENT_POSITION, counts)

    def set_degrees(self, deg: float) -> None:
        self.position = round(deg * 4096 / 360.0)


class FakeDynamixelBus:
    """Servos on one pty; :attr:`port` is the device path the driver opens."""

    def __init__(self, *servo_ids: int) -> None:
        self.servos = {i: FakeServo(i) for i in (servo_ids or (7,))}
        self.master, self._slave = os.openpty()
        tty.setraw(self.master)
        self.port = os.ttyname(self._slave)
        self.silent = False
        self.corrupt_next = 0
        self.reads = 0
        self.pings = 0
        self.sync_reads = 0
        self.writes = 0
        self.bad_crc_in = 0
        self.garbage_in = 0
        self._buf = bytearray()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="fake-dynamixel", daemon=True)

    def __enter__(self) -> "FakeDynamixelBus":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def servo(self, dxl_id: int = 7) -> FakeServo:
        return self.servos[dxl_id]

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    # -- serving ---------------------------------------------------------------

    def _serve(self) -> None:
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.05)
            if not r:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            self._buf += data
            while (pkt := self._next_packet()) is not None:
                self._handle(*pkt)

    def _next_packet(self) -> tuple[int, int, bytes] | None:
        """(id, instruction, params) of the next complete valid packet in the buffer, if any."""
        while True:
            i = self._buf.find(HEADER)
            if i < 0:
                keep = len(self._buf) - 3
                if keep > 0:
                    self.garbage_in += keep
                    del self._buf[:keep]
                return None
            if i > 0:
                self.garbage_in += i
                del self._buf[:i]
            if len(self._buf) < 7:
                return None
            length = struct.unpack_from("<H", self._buf, 5)[0]
            total = 7 + length
            if length < 3 or length > 1024:
                del self._buf[:1]
                continue
            if len(self._buf) < total:
                return None
            raw = bytes(self._buf[:total])
            del self._buf[:total]
            if crc16(raw[:-2]) != struct.unpack("<H", raw[-2:])[0]:
                self.bad_crc_in += 1
                continue
            body = unstuff(raw[7:-2])
            return raw[4], body[0], body[1:]

    def _send(self, dxl_id: int, error: int, data: bytes) -> None:
        if self.silent:
            return
        pkt = bytearray(packet(dxl_id, INST_STATUS, bytes([error]) + data))
        if self.corrupt_next > 0:
            self.corrupt_next -= 1
            pkt[-1] ^= 0xA5
        os.write(self.master, bytes(pkt))

    def _handle(self, dxl_id: int, inst: int, params: bytes) -> None:
        if inst == INST_SYNC_READ and dxl_id == BROADCAST_ID and len(params) >= 4:
            self.sync_reads += 1
            addr, n = struct.unpack_from("<HH", params)
            for sid in params[4:]:
                s = self.servos.get(sid)
                if s is not None:
                    self._send(sid, s.error, bytes(s.table[addr:addr + n]))
            return
        s = self.servos.get(dxl_id)
        if s is None:
            return                          # nobody with that id on the bus
        if inst == INST_PING:
            self.pings += 1
            self._send(dxl_id, s.error, struct.pack("<HB", s.model, s.firmware))
        elif inst == INST_READ and len(params) == 4:
            self.reads += 1
            addr, n = struct.unpack("<HH", params)
            if addr + n > len(s.table):
                self._send(dxl_id, 0x07, b"")      # data range / access error
            else:
                self._send(dxl_id, s.error, bytes(s.table[addr:addr + n]))
        elif inst == INST_WRITE and len(params) >= 2:
            self.writes += 1
            addr = struct.unpack_from("<H", params)[0]
            data = params[2:]
            s.table[addr:addr + len(data)] = data
            self._send(dxl_id, s.error, b"")
        else:
            self._send(dxl_id, 0x02, b"")          # instruction error
