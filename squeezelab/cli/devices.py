"""``squeezelab devices [--config FILE]``: is every device of the rig there, and how is it doing?

One row per kind of device of the rig (:data:`squeezelab.registry.KINDS`:
pressure, scale, tactile, camera, gripper, arm, trigger, hand): its driver, where it is (port, address, host), whether it answered,
its sample rate, the age of its last sample, dropped inputs, and -- when it
failed -- a one-line hint (no such port; permission denied -> dialout group;
no Bluetooth adapter / BlueZ missing; libusb missing; host unreachable;
missing extra -> ``pip install 'squeezelab[extra]'``).

Every device is probed at the same time, each with a short timeout
(``--timeout``, 3 s), so the command returns within a few seconds even when
nothing is plugged in.  Simulated devices are shown from a briefly run
simulated rig (two simulated seconds on the virtual clock: milliseconds).

Exit code: **0** when every configured device answered (simulated ones always
do; a device with driver ``none`` is not used), **1** when any device is
absent, failed, timed out or has no driver yet -- so a script can run
``squeezelab devices -c rig.toml && squeezelab collect -c rig.toml``.
A bad config exits with 2, as every command.

The probe contract
==================

Every real driver registers its probe with its config
(:func:`squeezelab.registry.register_driver`, ``probe="module:function"``)::

    async def probe(section, clock: Clock, timeout: float) -> DeviceStatus

* ``section`` is the driver's own settings (``cfg.rig.<kind>``, already of
  the driver's config class).  ``clock`` is a
  :class:`~squeezelab.clock.RealtimeClock` shared by all probes.
* It connects, waits for a few samples (or one answer), fills a
  :class:`~squeezelab.devices.DeviceStatus` -- ``kind``, ``driver``,
  ``where``, ``connected`` (True only if the device really answered),
  ``rate_hz``, ``latency_s``/``age_s`` when known, ``dropped``, ``detail``,
  and on failure ``hint``: one line telling the operator what to do -- and
  disconnects.  It leaves nothing running: ports closed, threads joined,
  child processes ended.
* It returns within ``timeout`` seconds.  The command gives up on it after
  ``timeout + 1`` s and shows "no answer"; a probe must therefore never block
  the event loop (blocking SDK calls go to a thread, or -- ur_rtde, which
  holds the GIL -- to a child process).
* It never moves anything: no gripper command, no arm motion, no tare.
* A failure may be returned (``connected=False`` with a hint) or raised as
  :class:`~squeezelab.devices.DeviceError` (its ``hint`` is shown).  Any other
  exception is shown as an error with a generic hint.  An SDK that is not
  installed should surface as ``ModuleNotFoundError`` at import (or
  :class:`~squeezelab.devices.MissingExtra`): the row then says which extra
  to install.

A driver whose module does not exist yet shows as "not implemented"; one
registered without a probe as "no probe".  Neither stops the other rows.
"""

from __future__ import annotations

import asyncio
import errno
import json
import socket
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Awaitable, Callable, Optional

import typer
from rich.markup import escape
from rich.table import Table

from squeezelab.cli import app, console
from squeezelab.clock import Clock, RealtimeClock, VirtualClock
from squeezelab import registry
from squeezelab.config import Config, load_config
from squeezelab.devices import DeviceError, DeviceStatus
from squeezelab.registry import KINDS

#: Seconds each real probe gets (``--timeout``), and the extra grace before the command gives up on it.
PROBE_TIMEOUT_S = 3.0
GRACE_S = 1.0
#: Simulated seconds the sim rig runs to measure its rates.
SIM_SECONDS = 2.0

OK_STATES = ("connected", "simulated", "not used")


@dataclass
class Row:
    """One line of the table: a device's status and what the command made of it."""

    status: DeviceStatus
    state: str          # connected | simulated | not used | not set | absent | no answer | error | not implemented | no probe

    @property
    def ok(self) -> bool:
        return self.state in OK_STATES

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self.status), "state": self.state, "ok": self.ok}


# ---------------------------------------------------------------------------
# Hints for errors that drivers did not phrase themselves
# ---------------------------------------------------------------------------


def hint_for(exc: BaseException) -> str:
    """A one-line suggestion for an exception a driver let through."""
    if isinstance(exc, DeviceError) and exc.hint:
        return exc.hint
    text = str(exc).lower()
    code = getattr(exc, "errno", None)
    if "libusb" in text:
        return "libusb missing: sudo apt install libusb-1.0-0"
    if isinstance(exc, ModuleNotFoundError):
        return f"pip install {exc.name}" if exc.name else "a Python module is missing"
    if isinstance(exc, PermissionError) or code in (errno.EACCES, errno.EPERM):
        return "permission denied: add the user to the dialout group (sudo usermod -aG dialout $USER), then log in again"
    if isinstance(exc, FileNotFoundError) or code == errno.ENOENT:
        return "no such port or file: is the device plugged in? check the config"
    if isinstance(exc, ConnectionRefusedError) or code == errno.ECONNREFUSED:
        return "the host refuses the connection: is the device on and its service running?"
    if isinstance(exc, (TimeoutError, socket.timeout)) or code in (errno.EHOSTUNREACH, errno.ENETUNREACH,
                                                                    errno.ETIMEDOUT):
        return "host unreachable: check the network cable and the IP address (ping it)"
    return f"{type(exc).__name__}: see the driver's documentation (docs/real-rig.md)"


def _where(section: Any) -> str:
    for attr in ("port", "address", "host", "serial", "name"):
        v = getattr(section, attr, None)
        if v:
            return str(v)
    return ""


# ---------------------------------------------------------------------------
# Probing
# ---------------------------------------------------------------------------


def _failed(kind: str, driver: str, where: str, state: str, detail: str, hint: str | None) -> Row:
    return Row(DeviceStatus(kind=kind, driver=driver, where=where, detail=detail, hint=hint), state)


def _load_probe(spec: registry.DriverSpec, where: str) -> Callable[..., Awaitable[DeviceStatus]] | Row:
    """The driver's registered ``probe``, or the row that says why there is none."""
    kind, driver = spec.kind, spec.name
    if spec.probe is None:
        return _failed(kind, driver, where, "no probe", f"the {driver!r} driver registers no probe",
                       "the driver needs a probe() (contract: squeezelab/cli/devices.py)")
    module, attr = spec.probe.split(":")
    try:
        probe = spec.load(spec.probe)
    except DeviceError as e:        # MissingExtra: the SDK is not installed
        return _failed(kind, driver, where, "absent", str(e), e.hint)
    except ModuleNotFoundError as e:
        if e.name == module:
            return _failed(kind, driver, where, "not implemented", f"{module} does not exist yet",
                           "this driver is not written yet: use driver = 'sim' for now")
        return _failed(kind, driver, where, "error", f"importing {module}: {e}", hint_for(e))
    except AttributeError:
        return _failed(kind, driver, where, "no probe", f"{module} has no {attr}()",
                       "the driver needs a probe() (contract: squeezelab/cli/devices.py)")
    except Exception as e:  # noqa: BLE001 - an SDK that fails to load (libusb missing, ...)
        return _failed(kind, driver, where, "error", f"importing {module}: {type(e).__name__}: {e}", hint_for(e))
    return probe


async def probe_real(kind: str, cfg: Config, clock: Clock, timeout: float) -> Row:
    """Probe one real device under the contract above; never raises."""
    section = getattr(cfg.rig, kind)
    driver, where = section.driver, _where(section)
    unset = cfg.rig.unset_settings([kind])
    if unset:       # a placeholder is never probed: it could be somebody else's machine
        return _failed(kind, driver, where, "not set", f"{', '.join(unset)} not set",
                       f"{' and '.join(unset)} {'is' if len(unset) == 1 else 'are'} not set in {cfg.source}: fill it in")
    probe = _load_probe(registry.spec_of(section), where)
    if isinstance(probe, Row):
        return probe
    try:
        status = await asyncio.wait_for(probe(section, clock, timeout), timeout + GRACE_S)
    except asyncio.TimeoutError:
        return _failed(kind, driver, where, "no answer", f"the probe did not return within {timeout + GRACE_S:.0f} s",
                       "check the cable, the power and the address in the config")
    except DeviceError as e:
        return _failed(kind, driver, where, "absent", str(e), hint_for(e))
    except Exception as e:  # noqa: BLE001 - one broken driver must not hide the others
        return _failed(kind, driver, where, "error", f"{type(e).__name__}: {e}", hint_for(e))
    if not isinstance(status, DeviceStatus):
        return _failed(kind, driver, where, "error", f"probe() returned {type(status).__name__}",
                       "the probe must return a DeviceStatus")
    status.kind, status.driver = kind, driver
    status.where = status.where or where
    if not status.connected and not status.hint:
        status.hint = "the device did not answer: check the cable, the power and the config"
    return Row(status, "connected" if status.connected else "absent")


def _all_sim(cfg: Config) -> Config:
    """The config with every real device replaced by its kind's default (simulated) driver,
    to build a simulated rig."""
    out = cfg.model_copy(deep=True)
    for kind, spec in cfg.rig.specs().items():
        if spec.real or spec.terminal:
            setattr(out.rig, kind, registry.default_driver(kind).config())
    return out


async def probe_sim(cfg: Config, kinds: list[str], seconds: float = SIM_SECONDS) -> list[Row]:
    """Build the simulated devices ``kinds`` (with a simulated bottle), run them for ``seconds``
    of simulated time, report them."""
    from squeezelab.rig import build_rig

    clock = VirtualClock()
    try:
        rig = build_rig(_all_sim(cfg), clock, kinds=("pressure", *kinds))
        await rig.connect()
    except Exception as e:  # noqa: BLE001
        return [_failed(k, "sim", "simulated", "error", f"the simulated rig failed: {e}", hint_for(e)) for k in kinds]
    try:
        rig.start()
        await clock.spawn(clock.sleep(seconds), name="devices-sim")
        devices = rig.devices()
        rows = []
        for kind in kinds:
            dev = devices.get(kind)
            if dev is None:
                rows.append(_failed(kind, "sim", "simulated", "error", "not built", None))
                continue
            st = dev.status()
            st.connected = True
            st.detail = st.detail or "simulated"
            rows.append(Row(st, "simulated"))
        return rows
    finally:
        await rig.close()


async def probe_rig(cfg: Config, timeout: float = PROBE_TIMEOUT_S) -> list[Row]:
    """One row per device kind, in the rig's order; every device probed in parallel."""
    specs = cfg.rig.specs()
    clock = RealtimeClock(switch_interval_s=None)
    # A driver that needs the terminal (a person at the keyboard) is asked whether it has one, never started.
    sim_kinds = [k for k, s in specs.items() if s.simulated and not s.terminal]
    real_kinds = [k for k, s in specs.items() if s.real or (s.used and s.terminal)]
    jobs: list[Awaitable[Any]] = [probe_real(k, cfg, clock, timeout) for k in real_kinds]
    if sim_kinds:
        jobs.append(probe_sim(cfg, sim_kinds))
    results = await asyncio.gather(*jobs)
    by_kind: dict[str, Row] = {}
    for r in results:
        for row in (r if isinstance(r, list) else [r]):
            by_kind[row.status.kind] = row
    for k, s in specs.items():
        if not s.used:
            by_kind[k] = Row(DeviceStatus(kind=k, driver=s.name, detail="not used"), "not used")
    return [by_kind[k] for k in KINDS]


# ---------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------

_STYLE = {"connected": "green", "simulated": "cyan", "not used": "dim", "not implemented": "yellow",
          "no probe": "yellow", "not set": "yellow"}


def _seconds(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x * 1000:.0f} ms" if x < 1.0 else f"{x:.1f} s"


def table(rows: list[Row], title: str) -> Table:
    """The rows as a table (hints are printed below it, one line each: see :func:`hints`)."""
    t = Table(title=title, title_justify="left")
    fixed = {"no_wrap": True}
    for col, kw in (("device", fixed), ("driver", fixed), ("where", {"overflow": "fold"}), ("state", fixed),
                    ("rate", {"justify": "right", **fixed}), ("age", {"justify": "right", **fixed}),
                    ("drops", {"justify": "right", **fixed})):
        t.add_column(col, **kw)
    for r in rows:
        s = r.status
        style = _STYLE.get(r.state, "red")
        age = _seconds(s.age_s) if s.latency_s is None else f"{_seconds(s.age_s)} (latency {_seconds(s.latency_s)})"
        # device text is not markup: "pip install 'squeezelab[ur]'" or an IPv6 "[::1]" must print as is
        t.add_row(escape(s.kind), escape(s.driver), escape(s.where or "-"), f"[{style}]{r.state}[/]",
                  f"{s.rate_hz:.1f} Hz" if s.rate_hz else "-", age, str(s.dropped) if s.dropped else "-")
    return t


def hints(rows: list[Row], verbose: bool = False) -> list[str]:
    """One line per device that is not ready: what to do (``verbose``: and what went wrong)."""
    out = []
    for r in rows:
        if r.ok:
            continue
        s = r.status
        line = f"[bold]{escape(s.kind)}[/]: {escape(s.hint or s.detail or r.state)}"
        if verbose and s.hint and s.detail:
            line += f"\n    [dim]{escape(s.detail)}[/]"
        out.append(line)
    return out


@app.command()
def devices(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="rig config (TOML); default: the simulated rig"),
    timeout: float = typer.Option(PROBE_TIMEOUT_S, "--timeout", min=0.2, max=60.0,
                                  help="seconds each device gets to answer"),
    set_: list[str] = typer.Option([], "--set", help="override a config value: section.key=value (repeatable)"),
    as_json: bool = typer.Option(False, "--json", help="print the rows as JSON"),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="show each failure's error next to its hint"),
) -> None:
    """Check every device of the rig (in parallel, a few seconds): connected, rate, age, and a hint on failure.

    Exit code 0 when every configured device answered, 1 otherwise."""
    cfg = load_config(config, sets=set_)
    rows = asyncio.run(probe_rig(cfg, timeout))
    if as_json:
        console.print_json(json.dumps([r.to_dict() for r in rows]))
    else:
        console.print(table(rows, f"rig {cfg.rig.name!r}: {sum(r.ok for r in rows)}/{len(rows)} ready"))
        for line in hints(rows, verbose):
            console.print(line, highlight=False)
    raise typer.Exit(0 if all(r.ok for r in rows) else 1)
