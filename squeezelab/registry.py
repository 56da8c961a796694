"""The driver registry: every driver of every kind of device, registered once, beside its code.

A driver is a config class (its settings, the ``[rig.<kind>]`` table) that
registers itself with :func:`register_driver`, naming the device class the
rig builds and the function ``squeezelab devices`` probes it with::

    @register_driver("arm", device="squeezelab.drivers.ur3:UR3Arm", probe="squeezelab.drivers.ur3:probe",
                     extra="ur", sdk=("rtde_control", "rtde_receive"))
    class UR3Config(Strict):
        driver: Literal["ur3"] = "ur3"      # the tag in rig.arm.driver
        host: str | None = None
        ...

Config classes live in light modules named ``*_config.py`` beside the driver
(``drivers/ur3_config.py`` beside ``drivers/ur3.py``; the simulator's twins in
``squeezelab/sim/devices_config.py``); :func:`discover` imports every such
module of ``squeezelab.drivers`` and ``squeezelab.sim``.  A config module
imports no SDK: the device and the probe are named as ``"module:attr"`` and
imported only when that driver is used; a missing SDK becomes
:class:`~squeezelab.devices.MissingExtra` (``pip install 'squeezelab[ur]'``).

Everything that needs the list of drivers reads it here: the config's union
per kind (:mod:`squeezelab.config`), the rig builder (:mod:`squeezelab.rig`),
``squeezelab devices`` and the driver table of ``docs/real-rig.md``
(:func:`markdown_table`, checked by a test).

How a device is built (:meth:`DriverSpec.build`):

* a real driver: ``Device(section, clock)`` -- it reads only its own section;
* a simulated one (``simulated=True``): ``Device(cfg, clock, engine)`` -- the
  whole config (the simulator's parameters) and the :class:`~squeezelab.sim.engine.SimEngine`,
  which the rig creates when any device it builds is simulated;
* ``device=None``: nothing (the ``none`` drivers: the kind is not used).

A probe is ``async def probe(section, clock, timeout) -> DeviceStatus`` (the
contract: :mod:`squeezelab.cli.devices`).
"""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
from dataclasses import dataclass
from typing import Any, Callable, Iterable

#: The kinds of device of a rig, in the order they are listed; each is an interface in
#: :mod:`squeezelab.devices` and a ``[rig.<kind>]`` table of the config.
KINDS: tuple[str, ...] = ("pressure", "scale", "tactile", "camera", "gripper", "arm", "trigger", "hand")

#: Packages whose ``*_config`` modules register drivers.
DRIVER_PACKAGES = ("squeezelab.drivers", "squeezelab.sim")


@dataclass(frozen=True)
class DriverSpec:
    """One registered driver."""

    kind: str
    name: str                       # rig.<kind>.driver
    config: type                    # its settings (a Strict model with ``driver: Literal[name]``)
    device: str | None              # "module:Class"; None: the kind is not used
    probe: str | None               # "module:function"; None: nothing to probe (simulated, or not used)
    extra: str | None = None        # pip extra that provides the SDK
    sdk: tuple[str, ...] = ()       # modules checked before building (an SDK imported late, e.g. in a child)
    simulated: bool = False         # built with the whole config and the SimEngine
    realtime: bool = False          # needs the real-time clock (a person in the loop)
    terminal: bool = False          # reads the keyboard and draws on the terminal itself
    default: bool = False           # the kind's default driver (the simulated rig)

    @property
    def used(self) -> bool:
        return self.device is not None

    @property
    def real(self) -> bool:
        """A device outside the simulator (hardware, or a person at the terminal)."""
        return self.used and not self.simulated

    @property
    def summary(self) -> str:
        doc = (self.config.__doc__ or "").strip()
        return " ".join(doc.split("\n\n")[0].split())

    def missing_sdk(self) -> Exception | None:
        from squeezelab.devices import MissingExtra

        for module in self.sdk:
            if importlib.util.find_spec(module) is None:
                return MissingExtra(self.name, module, self.extra or self.name)
        return None

    def load(self, target: str) -> Any:
        """Import ``"module:attr"``; an SDK that is not installed is a :class:`MissingExtra`."""
        from squeezelab.devices import MissingExtra

        module, attr = target.split(":")
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if self.extra is not None and e.name and not e.name.startswith("squeezelab"):
                raise MissingExtra(self.name, e.name, self.extra) from None
            raise
        return getattr(mod, attr)

    def build(self, cfg: Any, clock: Any, engine: Any = None) -> Any:
        """The device this driver serves for ``cfg.rig.<kind>`` (None for a ``none`` driver)."""
        from squeezelab.devices import DeviceError

        if self.device is None:
            return None
        section = getattr(cfg.rig, self.kind)
        if not isinstance(section, self.config):
            raise DeviceError(f"rig.{self.kind} is driver {section.driver!r}, not {self.name!r}")
        missing = self.missing_sdk()
        if missing is not None:
            raise missing
        cls = self.load(self.device)
        if self.simulated:
            if engine is None:
                raise DeviceError(f"the simulated {self.kind} ({self.name!r}) needs the simulator")
            return cls(cfg, clock, engine)
        return cls(section, clock)


_BY_KIND: dict[str, dict[str, DriverSpec]] = {k: {} for k in KINDS}
_BY_CLASS: dict[type, DriverSpec] = {}
_discovered = False


def register_driver(kind: str, *, device: str | None, probe: str | None = None, extra: str | None = None,
                    sdk: Iterable[str] = (), simulated: bool = False, realtime: bool = False,
                    terminal: bool = False, default: bool = False) -> Callable[[type], type]:
    """Class decorator: register a config class as the settings of one driver of ``kind``.

    The driver's name is the default of the class's ``driver`` field (its
    ``Literal`` tag), so it is written once."""
    if kind not in KINDS:
        raise ValueError(f"no device kind {kind!r} (known: {', '.join(KINDS)})")

    def deco(cls: type) -> type:
        field = getattr(cls, "model_fields", {}).get("driver")
        name = getattr(field, "default", None)
        if not isinstance(name, str) or not name:
            raise TypeError(f"{cls.__name__} needs a field `driver: Literal[...] = '<name>'` to register")
        old = _BY_KIND[kind].get(name)
        where = f"{cls.__module__}.{cls.__qualname__}"
        if old is not None and f"{old.config.__module__}.{old.config.__qualname__}" != where:
            raise ValueError(f"driver {name!r} for the {kind} is registered twice "
                             f"({old.config.__module__}.{old.config.__qualname__} and {where})")
        if default and any(s.default for s in _BY_KIND[kind].values() if s.name != name):
            raise ValueError(f"the {kind} has two default drivers")
        spec = DriverSpec(kind=kind, name=name, config=cls, device=device, probe=probe, extra=extra,
                          sdk=tuple(sdk), simulated=simulated, realtime=realtime, terminal=terminal,
                          default=default)
        _BY_KIND[kind][name] = spec
        _BY_CLASS[cls] = spec
        return cls

    return deco


def discover() -> None:
    """Import every driver config module (``*_config.py``) of :data:`DRIVER_PACKAGES`, once."""
    global _discovered
    if _discovered:
        return
    for pkg_name in DRIVER_PACKAGES:
        pkg = importlib.import_module(pkg_name)
        for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
            if info.name.endswith("_config"):
                importlib.import_module(f"{pkg_name}.{info.name}")
    _discovered = True
    for kind in KINDS:
        if not any(s.default for s in _BY_KIND[kind].values()):
            raise RuntimeError(f"no default driver registered for the {kind}")


def drivers(kind: str) -> dict[str, DriverSpec]:
    """The drivers of ``kind``, by name (the default first)."""
    discover()
    specs = _BY_KIND[kind]
    return dict(sorted(specs.items(), key=lambda kv: not kv[1].default))


def all_drivers() -> list[DriverSpec]:
    return [s for k in KINDS for s in drivers(k).values()]


def default_driver(kind: str) -> DriverSpec:
    return next(s for s in drivers(kind).values() if s.default)


def spec(kind: str, name: str) -> DriverSpec:
    from squeezelab.devices import DeviceError

    try:
        return drivers(kind)[name]
    except KeyError:
        raise DeviceError(f"no driver {name!r} for the {kind} (known: {', '.join(drivers(kind))})") from None


def spec_of(section: Any) -> DriverSpec:
    """The driver whose settings ``section`` is."""
    discover()
    return _BY_CLASS[type(section)]


def driver_tags() -> set[str]:
    return {s.name for s in all_drivers()}


def markdown_table() -> str:
    """The table of drivers in docs/real-rig.md (a test keeps the two equal)."""
    rows = ["| device | driver | extra | settings (`[rig.<device>]`) | what it is |",
            "|---|---|---|---|---|"]
    for s in all_drivers():
        keys = [k for k in s.config.model_fields if k != "driver"]
        extra = f"`[{s.extra}]`" if s.extra else ""
        what = s.summary + (" (simulated)" if s.simulated else "")
        rows.append(f"| {s.kind} | `{s.name}` | {extra} | {', '.join(f'`{k}`' for k in keys) or '—'} | {what} |")
    return "\n".join(rows) + "\n"


_BEGIN = "<!-- drivers: generated by `python -m squeezelab.registry --write docs/real-rig.md` -->\n"
_END = "<!-- end of the generated drivers -->\n"


def write_table(path: str) -> bool:
    """Replace the generated table in ``path`` (between its markers); True when it changed."""
    from pathlib import Path

    p = Path(path)
    text = p.read_text(encoding="utf-8")
    start, end = text.index(_BEGIN) + len(_BEGIN), text.index(_END)
    new = text[:start] + markdown_table() + text[end:]
    if new != text:
        p.write_text(new, encoding="utf-8")
    return new != text


if __name__ == "__main__":  # pragma: no cover - a maintainer's tool
    import sys

    from squeezelab import registry as _registry     # the module the drivers register with, not __main__

    if sys.argv[1:2] == ["--write"] and len(sys.argv) == 3:
        print("updated" if _registry.write_table(sys.argv[2]) else "up to date", sys.argv[2])
    else:
        sys.stdout.write(_registry.markdown_table())
