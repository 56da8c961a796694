"""A fake instrumented bottle as a BLE peripheral, and bleak backends that reach it.

bleak 3.1 lets a caller replace the platform's Bluetooth stack:
``BleakClient(device, backend=C)`` with ``C`` a subclass of
``bleak.backends.client.BaseBleakClient``, and ``BleakScanner(..., backend=S)``
(also through ``find_device_by_address/name(..., backend=S)``) with ``S`` a
subclass of ``bleak.backends.scanner.BaseBleakScanner``.  The classes here
implement those interfaces as a real backend does:

* the scanner reports advertisements through ``create_or_update_device`` and
  ``call_detection_callbacks``, with the peripheral object as the
  ``BLEDevice.details`` (BlueZ puts its D-Bus path there);
* ``connect`` fails with ``BleakDeviceNotFoundError`` when the peripheral is
  not advertising, and fills ``services`` with a ``BleakGATTServiceCollection``
  holding the pressure service and its notify characteristic, so that bleak's
  own ``BleakClient.start_notify(uuid, ...)`` resolves the UUID;
* notifications call the backend-level callback with a ``bytearray``;
* an unsolicited disconnect (:meth:`FakeBottle.drop_link`) calls the
  ``disconnected_callback``; the central's own ``disconnect()`` does not.

:class:`FakeAir` is one test's radio environment: which peripherals are in
range, whether there is an adapter (else ``BleakBluetoothNotAvailableError``)
and BlueZ (else ``FileNotFoundError``, as when the D-Bus socket is missing).
``air.backends()`` returns the (client, scanner) classes bound to it.
"""

from __future__ import annotations

import asyncio
import struct
from typing import Any, Callable, ClassVar

from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.descriptor import BleakGATTDescriptor
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import AdvertisementData, AdvertisementDataCallback, BaseBleakScanner
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import (
    BleakBluetoothNotAvailableError, BleakBluetoothNotAvailableReason, BleakDeviceNotFoundError, BleakError,
)
from bleak.uuids import normalize_uuid_str

PRESSURE_SERVICE = "0000c130-0000-1000-8000-00805f9b34fb"
PRESSURE_CHAR = "0000c138-0000-1000-8000-00805f9b34fb"


class FakeAir:
    """The radio environment of one test."""

    def __init__(self, adv_interval_s: float = 0.05) -> None:
        self.peripherals: list[FakeBottle] = []
        self.adapter = True          # False: no Bluetooth adapter (or powered off)
        self.bluez = True            # False: no BlueZ / D-Bus
        self.adv_interval_s = adv_interval_s
        self.scans = 0
        self.connect_attempts = 0

    def add(self, bottle: "FakeBottle") -> "FakeBottle":
        self.peripherals.append(bottle)
        return bottle

    def find(self, address: str) -> "FakeBottle | None":
        return next((p for p in self.peripherals if p.address.lower() == address.lower()), None)

    def check_stack(self) -> None:
        if not self.bluez:
            raise FileNotFoundError(2, "No such file or directory")
        if not self.adapter:
            raise BleakBluetoothNotAvailableError("no Bluetooth adapter found",
                                                  BleakBluetoothNotAvailableReason.NO_BLUETOOTH)

    def backends(self) -> tuple[type["FakeBleakClient"], type["FakeBleakScanner"]]:
        air = self

        class Client(FakeBleakClient):
            AIR = air

        class Scanner(FakeBleakScanner):
            AIR = air

        return Client, Scanner


class FakeBottle:
    """The bottle's nRF52840: advertises, accepts one central, notifies ``struct.pack(fmt, *source())``."""

    def __init__(
        self,
        *,
        address: str = "EB:9D:08:1A:E8:FD",
        name: str = "SqueezeBottle",
        rate_hz: float = 50.0,
        source: Callable[[], tuple[float, ...]] = lambda: (1013.25, 22.0),
        fmt: str = "<ff",
        char_uuid: str = PRESSURE_CHAR,
        service_uuid: str = PRESSURE_SERVICE,
    ) -> None:
        self.address = address
        self.name = name
        self.rate_hz = rate_hz
        self.source = source
        self.fmt = fmt
        self.char_uuid = normalize_uuid_str(char_uuid)
        self.service_uuid = normalize_uuid_str(service_uuid)
        self.advertising = True
        self.paused = False
        self.connects = 0
        self.drops = 0
        #: Every payload notified, in order.
        self.sent: list[bytes] = []
        self._central: FakeBleakClient | None = None
        self._subscribers: dict[int, NotifyCallback] = {}
        self._pending: list[bytes] = []
        self._task: asyncio.Task | None = None
        self.last_payload = b""

    # ------------------------------------------------------------------ test control
    def start(self) -> "FakeBottle":
        self._task = asyncio.get_running_loop().create_task(self._notify_loop())
        return self

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None

    def inject(self, *payloads: bytes) -> None:
        """Notify these raw payloads next, instead of readings."""
        self._pending.extend(payloads)

    def drop_link(self, down_for: float) -> None:
        """The link breaks (out of range, brown-out): the central is told at once; the bottle
        stops advertising for ``down_for`` seconds."""
        self.drops += 1
        central, self._central = self._central, None
        self._subscribers.clear()
        self.advertising = False
        if central is not None:
            central._link_dropped()
        asyncio.get_running_loop().call_later(down_for, self._come_back)

    def _come_back(self) -> None:
        self.advertising = True

    @property
    def connected(self) -> bool:
        return self._central is not None

    # ------------------------------------------------------------------ GATT server
    def gatt(self) -> BleakGATTServiceCollection:
        services = BleakGATTServiceCollection()
        service = BleakGATTService(None, 0x000A, self.service_uuid)
        services.add_service(service)
        services.add_characteristic(
            BleakGATTCharacteristic(None, 0x000B, self.char_uuid, ["read", "notify"], lambda: 20, service))
        return services

    def accept(self, central: "FakeBleakClient") -> None:
        if self._central is not None:
            raise BleakError("the bottle accepts one central at a time")
        self._central = central
        self.advertising = False          # a connected nRF52840 stops advertising
        self.connects += 1

    def release(self, central: "FakeBleakClient") -> None:
        if self._central is central:
            self._central = None
            self._subscribers.clear()
            self.advertising = True

    def subscribe(self, handle: int, callback: NotifyCallback) -> None:
        self._subscribers[handle] = callback

    def unsubscribe(self, handle: int) -> None:
        self._subscribers.pop(handle, None)

    async def _notify_loop(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.rate_hz
        next_t = loop.time()
        while True:
            next_t += period
            await asyncio.sleep(max(0.0, next_t - loop.time()))
            if self._central is None or not self._subscribers or self.paused:
                continue
            payload = self._pending.pop(0) if self._pending else struct.pack(self.fmt, *self.source())
            self.last_payload = payload
            self.sent.append(payload)
            for cb in list(self._subscribers.values()):
                cb(bytearray(payload))


class FakeBleakClient(BaseBleakClient):
    """``BaseBleakClient`` for :class:`FakeBottle` peripherals in a :class:`FakeAir`."""

    AIR: ClassVar[FakeAir]

    def __init__(self, address_or_ble_device: BLEDevice | str, services: Any = None, **kwargs: Any) -> None:
        super().__init__(address_or_ble_device, disconnected_callback=kwargs.get("disconnected_callback"),
                         timeout=kwargs.get("timeout", 10.0))
        details = address_or_ble_device.details if isinstance(address_or_ble_device, BLEDevice) else None
        self._peripheral: FakeBottle | None = details if isinstance(details, FakeBottle) else None
        self._connected = False

    @property
    def name(self) -> str:
        return self._peripheral.name if self._peripheral is not None else self.address

    @property
    def mtu_size(self) -> int:
        return 23

    async def connect(self, pair: bool, **kwargs: Any) -> None:
        air = self.AIR
        air.connect_attempts += 1
        air.check_stack()
        if self._connected:
            raise BleakError("Client is already connected")
        peripheral = self._peripheral or air.find(self.address)
        await asyncio.sleep(0.01)                     # connection setup takes a moment
        if peripheral is None or not peripheral.advertising or peripheral not in air.peripherals:
            raise BleakDeviceNotFoundError(self.address, f"Device with address {self.address} was not found.")
        peripheral.accept(self)
        self._peripheral = peripheral
        self.services = peripheral.gatt()
        self._connected = True

    async def disconnect(self) -> None:
        if self._connected and self._peripheral is not None:
            self._peripheral.release(self)
        self._connected = False
        self.services = None

    def _link_dropped(self) -> None:
        """Called by the peripheral: an unsolicited disconnect."""
        self._connected = False
        self.services = None
        if self._disconnected_callback is not None:
            self._disconnected_callback()

    async def pair(self, *args: Any, **kwargs: Any) -> None:
        return None

    async def unpair(self) -> None:
        return None

    @property
    def is_connected(self) -> bool:
        return self._connected

    def _need_link(self) -> FakeBottle:
        if not self._connected or self._peripheral is None:
            raise BleakError("Not connected")
        return self._peripheral

    async def read_gatt_char(self, characteristic: BleakGATTCharacteristic, *, use_cached: bool = False,
                             **kwargs: Any) -> bytearray:
        return bytearray(self._need_link().last_payload)

    async def read_gatt_descriptor(self, descriptor: BleakGATTDescriptor, *, use_cached: bool = False,
                                   **kwargs: Any) -> bytearray:
        self._need_link()
        raise BleakError(f"descriptor {descriptor.handle} cannot be read")

    async def write_gatt_char(self, characteristic: BleakGATTCharacteristic, data: Any, response: bool) -> None:
        self._need_link()
        raise BleakError(f"characteristic {characteristic.uuid} is not writable")

    async def write_gatt_descriptor(self, descriptor: BleakGATTDescriptor, data: Any) -> None:
        self._need_link()

    async def start_notify(self, characteristic: BleakGATTCharacteristic, callback: NotifyCallback,
                           **kwargs: Any) -> None:
        peripheral = self._need_link()
        if "notify" not in characteristic.properties:
            raise BleakError(f"characteristic {characteristic.uuid} does not notify")
        peripheral.subscribe(characteristic.handle, callback)

    async def stop_notify(self, characteristic: BleakGATTCharacteristic) -> None:
        self._need_link().unsubscribe(characteristic.handle)


class FakeBleakScanner(BaseBleakScanner):
    """``BaseBleakScanner`` that hears the advertising peripherals of a :class:`FakeAir`."""

    AIR: ClassVar[FakeAir]

    def __init__(self, detection_callback: AdvertisementDataCallback | None, service_uuids: list[str] | None,
                 scanning_mode: str = "active", **kwargs: Any) -> None:
        super().__init__(detection_callback, service_uuids)
        self._task: asyncio.Task | None = None

    async def start(self) -> None:
        self.AIR.check_stack()
        self.AIR.scans += 1
        self.seen_devices = {}
        self._task = asyncio.get_running_loop().create_task(self._listen())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None

    async def _listen(self) -> None:
        while True:
            for p in list(self.AIR.peripherals):
                if not p.advertising or not self.is_allowed_uuid([p.service_uuid]):
                    continue
                adv = AdvertisementData(local_name=p.name, manufacturer_data={}, service_data={},
                                        service_uuids=[p.service_uuid], tx_power=None, rssi=-55, platform_data=())
                device = self.create_or_update_device(p.address, p.address, p.name, p, adv)
                self.call_detection_callbacks(device, adv)
            await asyncio.sleep(self.AIR.adv_interval_s)
