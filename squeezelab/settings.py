"""The base of every config section: strict pydantic models, the value types they share, ConfigError.

Every section -- the top-level ones in :mod:`squeezelab.config`, each driver's
own (``drivers/*_config.py``, ``squeezelab/sim/devices_config.py``) and the
simulator's (:mod:`squeezelab.sim.params`) -- derives from :class:`Strict`.
This module imports nothing of squeezelab, so a driver's config module can be
read without loading the rest of the program (or its SDK).
"""

from __future__ import annotations

import math
import types
from typing import Annotated, Any, ClassVar, Literal, Union, get_args, get_origin

import annotated_types
from pydantic import BaseModel, ConfigDict, Field
from pydantic.fields import FieldInfo


class ConfigError(ValueError):
    """A config problem, already phrased as one line for the operator."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)

    #: Settings a real device cannot be reached without.  They default to None ("not set"):
    #: a shipped config never names an address that might belong to somebody else's machine.
    REQUIRED: ClassVar[tuple[str, ...]] = ()

    def unset(self) -> list[str]:
        """The names in :attr:`REQUIRED` that this section leaves unset."""
        return [k for k in self.REQUIRED if getattr(self, k) in (None, "")]


# Every number of the config is finite and inside a physical range, checked when the config
# loads (before anything runs): nan, inf and 1e9 Hz are refused in one line naming the key,
# the value and the range (:func:`range_at`, used by the loader's messages).  The ranges are
# wide -- what a real lab could need, not the defaults' neighbourhood -- and each says why.
# tests/test_config_bounds.py walks every numeric field and shows each bound holds.

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


def Finite(**bounds: float) -> Any:
    """A finite float inside ``bounds`` (pydantic's ``gt``/``ge``/``lt``/``le``): ``Finite(gt=0, le=60)``."""
    return Annotated[float, Field(allow_inf_nan=False, **bounds)]  # type: ignore[arg-type]


def Pair(**bounds: float) -> Any:
    """``[low, high]``, both finite floats inside ``bounds`` (the order is each field's own check)."""
    one = Finite(**bounds)
    return tuple[one, one]  # type: ignore[valid-type]


#: How old a device's sample may be before it counts as stale (s): a minute-old sample is no
#: live reading, and the control loop must not act on it.
StaleAfter = Finite(gt=0, le=60)
#: A timeout of a connection, a scan or a first answer (s): an hour is longer than anyone waits.
Timeout = Finite(gt=0, le=3600)
#: A serial line's baud rate: the slowest and fastest a USB serial adapter runs.
Baud = Annotated[int, Field(ge=300, le=4_000_000)]


# ---------------------------------------------------------------------------
# The range of a field, for messages
# ---------------------------------------------------------------------------

_BOUNDS = {annotated_types.Gt: (">", "gt"), annotated_types.Ge: (">=", "ge"),
           annotated_types.Lt: ("<", "lt"), annotated_types.Le: ("<=", "le")}


def _flatten(meta: list[Any]) -> list[Any]:
    out: list[Any] = []
    for m in meta:
        out += _flatten(list(m.metadata)) if isinstance(m, FieldInfo) else [m]
    return out


def _tag(model: type) -> Any:
    f = model.model_fields.get("driver") if isinstance(model, type) and issubclass(model, BaseModel) else None
    return f.default if f is not None else None


def _resolve(tp: Any, meta: list[Any], loc: tuple[Any, ...]) -> tuple[Any, list[Any]] | None:
    """The type and the constraints of the value at ``loc`` (a pydantic error's location) under ``tp``."""
    while get_origin(tp) is Annotated:
        args = get_args(tp)
        tp, meta = args[0], meta + list(args[1:])
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        members = [a for a in get_args(tp) if a is not type(None)]
        if len(members) == 1:
            return _resolve(members[0], meta, loc)
        if loc:             # a discriminated union: pydantic puts the member's tag in the location
            for m in members:
                if _tag(m) is not None and _tag(m) == loc[0]:
                    return _resolve(m, [], loc[1:])
        for m in members:
            found = _resolve(m, meta, loc)
            if found is not None:
                return found
        return None
    if not loc:
        return tp, _flatten(meta)
    head, rest = loc[0], loc[1:]
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        f = tp.model_fields.get(str(head))
        return None if f is None else _resolve(f.annotation, list(f.metadata), rest)
    args = get_args(tp)
    if origin is tuple and args:
        if len(args) == 2 and args[1] is Ellipsis:
            return _resolve(args[0], [], rest)
        return _resolve(args[int(head)], [], rest) if isinstance(head, int) and head < len(args) else None
    if origin in (list, set, frozenset) and args:
        return _resolve(args[0], [], rest)
    if origin is dict and len(args) == 2:
        return _resolve(args[1], [], rest)
    return None


def bounds_of(meta: list[Any]) -> list[tuple[str, Any]]:
    """The numeric bounds among a field's constraints, lower first: ``[(">", 0), ("<=", 60)]``."""
    out = []
    for m in _flatten(list(meta)):
        if type(m) in _BOUNDS:
            op, attr = _BOUNDS[type(m)]
            out.append((op, getattr(m, attr)))
    return sorted(out, key=lambda b: b[0][0] != ">")


def _num(v: Any) -> str:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    return f"{v:g}"


def range_at(model: type, loc: tuple[Any, ...]) -> str | None:
    """The allowed range of the number at ``loc`` under ``model``, as ``0 < x <= 60``; None where
    ``loc`` names no numeric field (or one with no bounds: then ``a finite number``)."""
    found = _resolve(model, [], tuple(loc))
    if found is None:
        return None
    tp, meta = found
    if get_origin(tp) is Literal or tp not in (int, float):
        return None
    bounds = bounds_of(meta)
    if not bounds:
        return "any finite number"
    lo = [b for b in bounds if b[0][0] == ">"]
    hi = [b for b in bounds if b[0][0] == "<"]
    flip = {">": "<", ">=": "<="}
    left = f"{_num(lo[0][1])} {flip[lo[0][0]]} " if lo else ""
    right = f" {hi[0][0]} {_num(hi[0][1])}" if hi else ""
    text = f"{left}x{right}"
    return text if tp is float else f"{text} (an integer)"


def describe_value(v: Any) -> str:
    """A value as the operator typed it: 1e+09, nan, inf, 3."""
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return _num(v)
