"""Settings of the instrumented bottle (BLE) driver (``squeezelab.drivers.ble_bottle``),
registered for ``rig.pressure.driver = "ble"``.

A light module: it imports no SDK, so the config can be read (and checked)
without the driver's extra installed.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from squeezelab.registry import register_driver
from squeezelab.settings import Finite, Pair, StaleAfter, Strict, Timeout


@register_driver("pressure", device="squeezelab.drivers.ble_bottle:BleBottle", probe="squeezelab.drivers.ble_bottle:probe")
class BleBottleConfig(Strict):
    """The instrumented bottle's nRF52840, streaming over BLE (bleak)."""

    driver: Literal["ble"] = "ble"
    address: str | None = Field(None, description="MAC address (Linux) or UUID (macOS)")
    name: str | None = Field(None, description="advertised name, used when no address is given")
    char_uuid: str = "0000c138-0000-1000-8000-00805f9b34fb"
    payload_format: str = Field("<ff", description="struct format: pressure, temperature")
    pressure_scale: Finite(gt=0, le=1e6) = Field(
        100.0, description="payload unit to Pa (mbar -> Pa = 100; MPa -> Pa = 1e6, the largest unit a sensor sends)")
    scan_timeout_s: Timeout = 10.0
    connect_timeout_s: Timeout = 20.0
    reconnect_min_s: Timeout = 0.5
    reconnect_max_s: Timeout = 10.0
    first_sample_timeout_s: Timeout = Field(5.0, description="connected, but no notification: give up")
    silent_reconnect_s: Timeout = Field(3.0, description="no notification for this long: reconnect")
    plausible_pa: Pair(ge=0, le=100e6) = Field(
        (1_000.0, 1_500_000.0), description="readings outside [low, high] Pa are dropped (MS5803-14BA: 0-14 bar; "
                                            "absolute pressure: 0 (vacuum) to 100 MPa)")
    stale_after_s: StaleAfter = 0.25

    @field_validator("payload_format")
    @classmethod
    def _payload_format(cls, v: str) -> str:
        import struct

        try:
            n = len(struct.unpack(v, bytes(struct.calcsize(v))))
        except struct.error as e:
            raise ValueError(f"not a struct format ({e})") from None
        if n not in (1, 2) or any(c in v for c in "sSpP?xc"):
            raise ValueError("payload_format must unpack to 1 or 2 numbers: pressure[, temperature]")
        return v

    @model_validator(mode="after")
    def _address_or_name(self) -> "BleBottleConfig":
        if not self.address and not self.name:
            raise ValueError("give the bottle's BLE 'address' or its advertised 'name'")
        lo, hi = self.plausible_pa
        if not lo < hi:
            raise ValueError("plausible_pa must be [low, high] with low < high")
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError("reconnect_min_s must not exceed reconnect_max_s")
        return self
