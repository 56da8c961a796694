"""The instrumented bottle: an MS5803 pressure sensor behind an nRF52840, streaming over BLE (bleak).

The bottle's firmware notifies one characteristic (the lab's PRESSURE
characteristic, ``0000c138-0000-1000-8000-00805f9b34fb``) with
``payload_format`` (default ``<ff``: 8 bytes, little-endian float32 pressure in
mbar, then float32 temperature in degC).  The driver

* finds the bottle by scanning -- for its ``address`` or, without one, its
  advertised ``name`` -- and connects with the ``BLEDevice`` the scan returned
  (bleak's advice: re-scan before every reconnect rather than connect to a
  bare address);
* subscribes to the characteristic and timestamps every notification on
  arrival with ``clock.now()``; publishes ``value x pressure_scale`` (Pa) into
  ``self.pressure`` and degC into ``self.temperature``;
* drops (counts with ``Stream.drop`` and logs) payloads of the wrong length,
  non-finite values and pressures outside ``plausible_pa`` -- never raises in
  the notification callback;
* when the link drops (bleak's ``disconnected_callback``) sets
  ``link_up = False`` at once -- the protocol ends the trial as a fault and
  waits -- and :meth:`run` re-scans and reconnects with exponential backoff
  (``reconnect_min_s`` doubling up to ``reconnect_max_s``); ``link_up`` turns
  True again with the first good notification.  A link that stays connected
  but goes silent for ``silent_reconnect_s`` is treated the same way.

bleak picks the platform's Bluetooth stack (BlueZ over D-Bus on Linux).
:class:`BleakBackends` is the seam for another one: tests give a fake
peripheral's ``BaseBleakClient``/``BaseBleakScanner`` subclasses, which bleak
accepts through its ``backend=`` arguments.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
from dataclasses import dataclass
from typing import Any, Callable

from bleak import BleakClient, BleakScanner
from bleak.backends.client import BaseBleakClient
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import BaseBleakScanner
from bleak.exc import (
    BleakBluetoothNotAvailableError, BleakCharacteristicNotFoundError, BleakDeviceNotFoundError, BleakError,
)

from squeezelab.clock import Clock
from squeezelab.devices import DeviceError, DeviceStatus, PressureSensor
from squeezelab.drivers.ble_bottle_config import BleBottleConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BleakBackends:
    """Which bleak backends to use; None = the platform's own (BlueZ, CoreBluetooth, WinRT)."""

    client: type[BaseBleakClient] | None = None
    scanner: type[BaseBleakScanner] | None = None


#: What :func:`make` and :func:`probe` use.  Tests replace it with a fake peripheral's backends.
DEFAULT_BACKENDS = BleakBackends()


# ---------------------------------------------------------------------------
# Payload and backoff: pure helpers
# ---------------------------------------------------------------------------


class PayloadDecoder:
    """One notification -> (pressure Pa, temperature degC or None), or the reason to drop it."""

    def __init__(self, fmt: str, scale: float, plausible_pa: tuple[float, float]) -> None:
        self.struct = struct.Struct(fmt)
        self.scale = scale
        self.low, self.high = plausible_pa

    def decode(self, data: bytes | bytearray) -> tuple[float, float | None] | str:
        if len(data) != self.struct.size:
            return f"length {len(data)}, expected {self.struct.size}"
        values = self.struct.unpack(bytes(data))
        if not all(math.isfinite(v) for v in values):
            return "non-finite value"
        pa = float(values[0]) * self.scale
        if not self.low <= pa <= self.high:
            return "pressure out of range"
        return pa, (float(values[1]) if len(values) > 1 else None)


class Backoff:
    """Delays ``low, 2 low, 4 low, ...`` capped at ``high``; ``reset`` starts over."""

    def __init__(self, low: float, high: float) -> None:
        self.low = low
        self.high = high
        self._next = low

    def next(self) -> float:
        d = self._next
        self._next = min(self.high, self._next * 2.0)
        return d

    def reset(self) -> None:
        self._next = self.low

    @property
    def upcoming(self) -> float:
        """The delay the next call to :meth:`next` returns."""
        return self._next


def ble_error(e: BaseException, what: str) -> DeviceError:
    """Turn bleak's and the OS's errors into one line and a hint for the operator."""
    if isinstance(e, DeviceError):
        return e
    if isinstance(e, BleakBluetoothNotAvailableError):
        return DeviceError(f"{what}: Bluetooth is not available ({e})",
                           hint="no Bluetooth adapter, or it is off: plug it in, `rfkill unblock bluetooth`, "
                                "`bluetoothctl power on`")
    if isinstance(e, (FileNotFoundError, ConnectionRefusedError)):
        return DeviceError(f"{what}: cannot reach BlueZ over D-Bus ({e})",
                           hint="BlueZ missing or not running: `sudo apt install bluez`, "
                                "`sudo systemctl start bluetooth`")
    if isinstance(e, PermissionError):
        return DeviceError(f"{what}: permission denied by BlueZ ({e})",
                           hint="add the user to the bluetooth group (sudo usermod -aG bluetooth $USER)")
    if isinstance(e, BleakCharacteristicNotFoundError):
        return DeviceError(f"{what}: the bottle has no characteristic {e.char_specifier}",
                           hint="check rig.pressure.char_uuid against the firmware (the lab's PRESSURE is C138)")
    if isinstance(e, BleakDeviceNotFoundError):
        return DeviceError(f"{what}: {e}", hint="is the bottle switched on, charged and not connected to another host?")
    if isinstance(e, asyncio.TimeoutError):
        return DeviceError(f"{what}: timed out", hint="move the bottle closer to the adapter; is it advertising?")
    if isinstance(e, (BleakError, OSError)):
        return DeviceError(f"{what}: {type(e).__name__}: {e}", hint="check the bottle and the Bluetooth adapter")
    return DeviceError(f"{what}: unexpected {type(e).__name__}: {e}")


# ---------------------------------------------------------------------------
# The driver
# ---------------------------------------------------------------------------


class BleBottle(PressureSensor):
    """The bottle's pressure notifications, with reconnection."""

    driver = "ble"

    def __init__(self, cfg: BleBottleConfig, clock: Clock, backends: BleakBackends | None = None) -> None:
        super().__init__(clock, cfg.stale_after_s)
        self.cfg = cfg
        self.backends = backends or DEFAULT_BACKENDS
        self.decoder = PayloadDecoder(cfg.payload_format, cfg.pressure_scale, cfg.plausible_pa)
        self.backoff = Backoff(cfg.reconnect_min_s, cfg.reconnect_max_s)
        self.link_up = False               # True once good notifications flow
        self.connects = 0                  # links established (first + reconnects)
        self.link_losses = 0
        self._client: BleakClient | None = None
        self._generation = 0               # which link a notification belongs to
        self._lost = False                 # the current link is gone (or was declared silent)
        self._closing = False
        self._last_rx = -math.inf

    @property
    def where(self) -> str:
        return self.cfg.address or f"name {self.cfg.name!r}"

    # ------------------------------------------------------------------ lifecycle
    async def connect(self) -> None:
        """Scan, connect, subscribe, and return once the first good notification arrived."""
        self._closing = False
        await self._open_link(self.cfg.scan_timeout_s, self.cfg.connect_timeout_s)
        if not await self.clock.wait_until(lambda: self.link_up, self.cfg.first_sample_timeout_s, poll=0.02):
            await self._close_link()
            raise DeviceError(
                f"connected to the bottle, but no pressure notification within {self.cfg.first_sample_timeout_s:g} s",
                hint=f"is the firmware streaming on {self.cfg.char_uuid} with payload {self.cfg.payload_format!r}?",
            )
        self.connected = True

    async def run(self) -> None:
        """Watch the link; when it is lost (or silent), re-scan and reconnect with backoff."""
        while not self._closing:
            await self.clock.wait_until(self._needs_reconnect, timeout=1.0, poll=0.02)
            if self._closing or not self._needs_reconnect():
                continue
            if not self._lost:
                log.warning("bottle: no notification for %.1f s; reconnecting", self.cfg.silent_reconnect_s)
                self._link_lost()
            await self._close_link()
            await self._reconnect()

    async def disconnect(self) -> None:
        self._closing = True
        self.link_up = False
        await self._close_link()
        self.connected = False

    # ------------------------------------------------------------------ the link
    def _needs_reconnect(self) -> bool:
        if self._lost or self._client is None:
            return True
        return self.link_up and self.clock.now() - self._last_rx > self.cfg.silent_reconnect_s

    async def _reconnect(self) -> None:
        self.backoff.reset()
        while True:
            delay = self.backoff.next()
            await self.clock.sleep(delay)
            try:
                await self._open_link(self.cfg.scan_timeout_s, self.cfg.connect_timeout_s)
            except DeviceError as e:
                log.warning("bottle: reconnect failed (%s); next try in %.1f s", e, self.backoff.upcoming)
                continue
            await self.clock.wait_until(lambda: self.link_up or self._lost, self.cfg.first_sample_timeout_s,
                                        poll=0.02)
            if self.link_up:
                log.warning("bottle: link back after %d loss(es)", self.link_losses)
                return
            log.warning("bottle: %s; trying again",
                        "link lost again at once" if self._lost else "reconnected, but no notifications")
            await self._close_link()

    async def _find(self, scan_timeout: float) -> BLEDevice:
        cfg = self.cfg
        kw: dict[str, Any] = {}
        if self.backends.scanner is not None:
            kw["backend"] = self.backends.scanner
        if cfg.address:
            device = await BleakScanner.find_device_by_address(cfg.address, timeout=scan_timeout, **kw)
        else:
            assert cfg.name is not None
            device = await BleakScanner.find_device_by_name(cfg.name, timeout=scan_timeout, **kw)
        if device is None:
            raise DeviceError(f"bottle {self.where} not found in a {scan_timeout:g} s scan",
                              hint="is the bottle switched on, charged, in range, and not connected to another host?")
        return device

    async def _open_link(self, scan_timeout: float, connect_timeout: float) -> None:
        """Scan, connect and subscribe; DeviceError with a hint on any failure."""
        try:
            device = await self._find(scan_timeout)
        except Exception as e:  # noqa: BLE001 - every failure becomes one line with a hint
            raise ble_error(e, f"scanning for the bottle {self.where}") from None
        kw: dict[str, Any] = {}
        if self.backends.client is not None:
            kw["backend"] = self.backends.client
        client = BleakClient(device, disconnected_callback=self._on_disconnected, timeout=connect_timeout, **kw)
        self._generation += 1
        self._client = client
        self._lost = False
        try:
            await asyncio.wait_for(client.connect(), connect_timeout)
            await client.start_notify(self.cfg.char_uuid, self._notification_handler(self._generation))
        except BaseException as e:
            self._client = None
            await self._disconnect_quietly(client)
            if isinstance(e, asyncio.CancelledError):
                raise
            raise ble_error(e, f"connecting to the bottle {device.address}") from None
        self.connects += 1
        log.info("bottle: connected to %s (link %d)", device.address, self.connects)

    async def _close_link(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            await self._disconnect_quietly(client)

    async def _disconnect_quietly(self, client: BleakClient) -> None:
        try:
            await asyncio.wait_for(client.disconnect(), 5.0)
        except (Exception, asyncio.TimeoutError) as e:  # noqa: BLE001 - the link is going anyway
            log.debug("bottle: disconnect: %r", e)

    def _link_lost(self) -> None:
        self.link_up = False
        self._lost = True
        self.link_losses += 1

    def _on_disconnected(self, client: BleakClient) -> None:
        """bleak's disconnected_callback: the link is down *now*."""
        if self._closing or client is not self._client:
            return
        log.warning("bottle: BLE link lost")
        self._link_lost()

    def _notification_handler(self, generation: int) -> Callable[[Any, bytearray], None]:
        def on_notify(_sender: Any, data: bytearray) -> None:
            t = self.clock.now()
            if generation != self._generation or self._lost:
                return                      # a straggler from a link we gave up
            decoded = self.decoder.decode(data)
            if isinstance(decoded, str):
                self._drop(decoded, bytes(data))
                return
            pa, temp = decoded
            self.pressure.publish(pa, t)
            if temp is not None:
                self.temperature.publish(temp, t)
            self._last_rx = t
            if not self.link_up:
                self.link_up = True
        return on_notify

    def _drop(self, reason: str, data: bytes) -> None:
        self.pressure.drop(reason)
        n = self.pressure.drop_reasons[reason]
        if n <= 5 or n % 100 == 0:
            log.warning("bottle: dropped notification: %s (%s) [%d so far]", reason, data.hex(), n)

    def status(self) -> DeviceStatus:
        st = super().status()
        st.connected = self.connected and self.link_up
        parts = []
        if self.link_losses:
            parts.append(f"{self.link_losses} link loss(es)")
        t = self.temperature.latest()
        if t is not None:
            parts.append(f"{t.value:.1f} degC")
        st.detail = "; ".join(parts)
        return st


async def probe(c: BleBottleConfig, clock: Clock, timeout: float) -> DeviceStatus:
    """``squeezelab devices``: scan, connect, wait for a few notifications, disconnect."""
    # The scan gets most of the time; connecting and the first notification the rest.
    scan = max(0.5, 0.6 * timeout)
    short = c.model_copy(update={"scan_timeout_s": scan, "connect_timeout_s": max(0.5, timeout - scan),
                                 "first_sample_timeout_s": max(0.5, timeout - scan)})
    dev = BleBottle(short, clock, DEFAULT_BACKENDS)
    start = clock.now()
    try:
        await asyncio.wait_for(dev.connect(), timeout)
    except (DeviceError, asyncio.TimeoutError) as e:
        await dev.disconnect()
        err = e if isinstance(e, DeviceError) else ble_error(e, f"bottle {dev.where}")
        return DeviceStatus(kind=dev.kind, driver=dev.driver, where=dev.where, detail=str(err), hint=err.hint)
    try:
        n0 = dev.pressure.count
        await clock.wait_until(lambda: dev.pressure.count >= n0 + 5, max(0.2, timeout - (clock.now() - start)),
                               poll=0.02)
        return dev.status()
    finally:
        await dev.disconnect()
