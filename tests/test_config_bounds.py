"""Every number of the config is finite and inside a physical range, refused in one line when the
config loads (before anything runs).

The test does not list the fields: it walks the config's models -- every section, each registered
driver's settings (the members of each ``rig.<kind>`` union), the simulator's parameters, the
agents, tuples, lists and dicts of numbers -- and, for every numeric leaf it finds, sets nan, inf,
-inf and a value past each end of its range through the path ``--set key=value`` takes
(:func:`squeezelab.config.load_config` with ``sets``), and checks the one-line message.
"""

from __future__ import annotations

import math
import subprocess
import sys
import types
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import annotated_types
import pytest
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from squeezelab import paper, registry
from squeezelab.config import Config, ConfigError, bottle_presets, load_config, shipped_rig

#: Settings a driver's section cannot validate without (it is not a number; the walker needs it
#: only to reach the driver's numbers).
NEEDS = {("pressure", "ble"): ['rig.pressure.address="AA:BB:CC:DD:EE:FF"']}

#: Numeric fields allowed to have no upper (or lower) bound, each with the reason.  Every other
#: numeric field must be bounded on both sides: a new field without a range fails this test.
NO_UPPER_BOUND: dict[str, str] = {}
NO_LOWER_BOUND: dict[str, str] = {}

_OPS = {annotated_types.Gt: "gt", annotated_types.Ge: "ge", annotated_types.Lt: "lt", annotated_types.Le: "le"}


@dataclass
class Leaf:
    """One number of the config: where it is, how to set it, its bounds."""

    key: str                    # the --set key (dotted)
    shown: str                  # the key as the error names it (with a tuple index)
    kind: type                  # int or float
    bounds: dict[str, float]
    build: Any                  # value -> what --set assigns to `key` (the whole tuple for an element)
    prefix: list[str] = field(default_factory=list)   # --set items that select the driver

    def valid(self) -> float:
        b = self.bounds
        lo = b.get("ge", b.get("gt"))
        hi = b.get("le", b.get("lt"))
        if lo is not None and hi is not None:
            v = lo if "ge" in b else (hi if "le" in b else (lo + hi) / 2)
        elif lo is not None:
            v = lo if "ge" in b else lo + 1
        elif hi is not None:
            v = hi if "le" in b else hi - 1
        else:
            v = 0
        return int(math.ceil(v)) if self.kind is int else float(v)

    def outside(self) -> list[float]:
        """A value just past each end of the range (beyond by a margin a typo would make)."""
        out = []
        b = self.bounds
        if "le" in b or "lt" in b:
            hi = b.get("le", b.get("lt"))
            out.append(hi + max(abs(hi), 1.0) if "le" in b else hi)
        if "ge" in b or "gt" in b:
            lo = b.get("ge", b.get("gt"))
            out.append(lo - max(abs(lo), 1.0) if "ge" in b else lo)
        return [int(v) if self.kind is int else float(v) for v in out]


def _toml(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return repr(v)


def _constraints(meta: list[Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for m in meta:
        if isinstance(m, FieldInfo):
            out.update(_constraints(list(m.metadata)))
        elif type(m) in _OPS:
            out[_OPS[type(m)]] = getattr(m, _OPS[type(m)])
    return out


def _unwrap(tp: Any, meta: list[Any]) -> tuple[Any, list[Any]]:
    while get_origin(tp) is Annotated:
        tp, *more = get_args(tp)
        meta = meta + more
    return tp, meta


def _walk(tp: Any, meta: list[Any], key: str, shown: str, default: Any, build: Any, prefix: list[str],
          out: list[Leaf]) -> None:
    tp, meta = _unwrap(tp, meta)
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        members = [a for a in get_args(tp) if a is not type(None)]
        models = [m for m in members if isinstance(m, type) and issubclass(m, BaseModel)]
        if models and key.startswith("rig."):          # a device: one section per registered driver
            kind = key.split(".")[1]
            for m in models:
                name = m.model_fields["driver"].default
                sel = [f"rig.{kind}.driver={name}"] + NEEDS.get((kind, name), [])
                _walk(m, [], key, shown, None, build, sel, out)
            return
        for m in members:
            _walk(m, meta, key, shown, default, build, prefix, out)
        return
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        for name, f in tp.model_fields.items():
            d = f.get_default(call_default_factory=True)
            _walk(f.annotation, list(f.metadata), f"{key}.{name}".lstrip("."), f"{shown}.{name}".lstrip("."),
                  d, None, prefix, out)
        return
    if origin is Literal or tp in (bool, str) or tp is type(None):
        return
    if tp in (int, float):
        out.append(Leaf(key, shown, tp, _constraints(meta), build or (lambda v: v), prefix))
        return
    args = get_args(tp)
    if origin in (tuple, list):
        if origin is list or args[-1] is Ellipsis:          # any length: as many as the default, at least one
            elems = [args[0]] * max(len(default or ()), 1)
        else:
            elems = list(args)
        for i, et in enumerate(elems):
            def whole(v: Any, i: int = i, et: Any = et, elems: list[Any] = elems, default: Any = default) -> list[Any]:
                base = list(default) if default else [_sibling(e) for e in elems]
                base[i] = v
                return base
            _walk(et, [], key, f"{shown}.{i}", None, whole, prefix, out)
        return
    if origin is dict:
        # a dict of named entries (the arm's poses): a new entry, each number of it in turn
        _walk(args[1], [], f"{key}.probe", f"{shown}.probe", None, None, prefix, out)
        return
    raise AssertionError(f"{shown}: the walker does not know the type {tp!r}")


def _sibling(tp: Any) -> Any:
    """A valid value of a tuple's element type (for the elements the test does not change)."""
    tp, meta = _unwrap(tp, [])
    leaf = Leaf("", "", tp, _constraints(meta), None)
    return leaf.valid()


def leaves() -> list[Leaf]:
    out: list[Leaf] = []
    _walk(Config, [], "", "", None, None, [], out)
    return out


LEAVES = leaves()


def _load(leaf: Leaf, value: Any) -> Config:
    return load_config(None, sets=[*leaf.prefix, f"{leaf.key}={_toml(leaf.build(value))}"])


def test_the_walk_reaches_every_section_and_every_registered_driver():
    shown = {l.shown for l in LEAVES}
    for section in ("seed", "protocol.rate_hz", "protocol.p_init_window_pa.1", "safety.w_min_mm", "agents.pi.kp_mm_pa",
                    "agents.act.lr", "agents.act.image_size.0", "agents.manual.poll_s", "episodes.flush_s",
                    "sim.atmosphere_pa", "sim.bottle.liquid.density_g_ml", "sim.devices.scale.rate_max_hz",
                    "sim.operator.interval_s.0", "sim.hand.strategy_best.3", "rig.rt_priority",
                    "rig.arm.poses.probe.5", "rig.arm.joint_poses.probe.0", "rig.tactile.taxel_order.3"):
        assert section in shown, section
    walked = {(l.key.split(".")[1], l.prefix[0].split("=")[1]) for l in LEAVES if l.prefix}
    for kind in registry.KINDS:
        for name, spec in registry.drivers(kind).items():
            own: list[Leaf] = []
            _walk(spec.config, [], f"rig.{kind}", f"rig.{kind}", None, None, [], own)
            if own:
                assert (kind, name) in walked, f"rig.{kind} driver {name}: numbers not walked"
    print(f"\n{len(LEAVES)} numeric fields walked")


def test_every_number_has_a_range_or_is_listed_with_its_reason():
    no_upper = sorted({l.shown for l in LEAVES if "le" not in l.bounds and "lt" not in l.bounds})
    no_lower = sorted({l.shown for l in LEAVES if "ge" not in l.bounds and "gt" not in l.bounds})
    print(f"\nfields with no upper bound (any finite value above the lower one): {no_upper or 'none'}")
    print(f"fields with no lower bound: {no_lower or 'none'}")
    assert set(no_upper) <= set(NO_UPPER_BOUND), f"give these a physical upper bound: {sorted(set(no_upper) - set(NO_UPPER_BOUND))}"
    assert set(no_lower) <= set(NO_LOWER_BOUND), f"give these a physical lower bound: {sorted(set(no_lower) - set(NO_LOWER_BOUND))}"


def test_the_defaults_and_every_drivers_defaults_validate():
    assert load_config(None) == Config.model_validate(load_config(None).model_dump())
    Config()
    for prefix in {tuple(l.prefix) for l in LEAVES if l.prefix}:
        load_config(None, sets=list(prefix))


@pytest.mark.parametrize("leaf", LEAVES, ids=[f"{(l.prefix[0] + ':') if l.prefix else ''}{l.shown}" for l in LEAVES])
def test_nan_inf_and_out_of_range_are_refused_in_one_line(leaf):
    bad = [math.nan, math.inf, -math.inf, *leaf.outside()]
    for v in bad:
        with pytest.raises(ConfigError) as e:
            _load(leaf, v)
        msg = str(e.value)
        assert "\n" not in msg
        assert msg.startswith(f"command line: {leaf.shown} = "), msg
        assert "allowed" in msg, msg
        if isinstance(v, float) and not math.isfinite(v):
            assert f"= {v} is not a finite number" in msg, msg
        else:
            assert "is out of range" in msg, msg


def test_the_rate_and_the_gains_of_the_issue():
    with pytest.raises(ConfigError) as e:
        load_config(None, sets=["protocol.rate_hz=1e9"])
    assert str(e.value) == "command line: protocol.rate_hz = 1e+09 is out of range: allowed 1 <= x <= 1000"
    for raw, what in (("-1", "-1 is out of range"), ("nan", "nan is not a finite number"),
                      ("inf", "inf is not a finite number")):
        with pytest.raises(ConfigError) as e:
            load_config(None, sets=[f"agents.pi.kp_mm_pa={raw}"])
        assert str(e.value) == f"command line: agents.pi.kp_mm_pa = {what}: allowed 0 <= x <= 0.1"


def test_a_bad_number_in_a_file_names_the_file_and_the_range(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text("[sim.devices.pressure]\nrate_hz = nan\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert str(e.value) == f"{p}: sim.devices.pressure.rate_hz = nan is not a finite number: allowed 0 < x <= 10000"


@pytest.mark.parametrize("sets, needle", [
    (["agents.pi.kp_mm_pa=0", "agents.pi.ki_mm_pa_s=0"], "the controller would never move"),
    (["sim.bottle.fill_g=400"], "fill_g (400 g) is more than the bottle holds"),
    (["sim.bottle.residual_g=300"], "residual_g (300 g) must be less than fill_g"),
    (["sim.bottle.orifice.diameter_mm=70"], "must be narrower than the bottle's diameter_mm"),
    (["sim.devices.scale.rate_min_hz=10"], "rate_min_hz (10) must not exceed rate_max_hz (4)"),
    (["sim.devices.gripper.min_width_mm=90"], "min_width_mm (90) must be less than max_width_mm"),
    (["rig.trigger.driver=keyboard", "rig.trigger.step=0.2"], "step (0.2) must not exceed big_step"),
    (["agents.manual.trial_s=0.01"], "poll_s (0.05 s) must be shorter than trial_s"),
    (["safety.w_min_mm=70"], "must be wider than safety.w_min_mm"),
    (["protocol.open_width_mm=60"], "open_width_mm (60 mm) must be wider than the grasp"),
    (["protocol.p_init_window_pa=[100.0, -100.0]"], "low <= high"),
    (["protocol.open_width_mm=90"], "wider than the simulated gripper opens (sim.devices.gripper.max_width_mm = 82.9 mm)"),
    (["sim.devices.gripper.min_width_mm=25"], "narrower than the simulated gripper closes"),
    (["sim.hand.interval_s=[2.0, 1.0]"], "interval_s must be [low, high] with 0 < low <= high"),
    (['rig.pressure.driver=ble', 'rig.pressure.address="AA:BB:CC:DD:EE:FF"', "rig.pressure.reconnect_min_s=20"],
     "reconnect_min_s must not exceed reconnect_max_s"),
])
def test_cross_field_checks_are_one_line(sets, needle):
    with pytest.raises(ConfigError) as e:
        load_config(None, sets=sets)
    assert needle in str(e.value) and "\n" not in str(e.value) and "Value error" not in str(e.value)


def test_shipped_rigs_presets_and_the_papers_numbers_are_inside():
    load_config(shipped_rig("paper"))
    for name in bottle_presets():
        load_config(None, sets=[f"sim.bottle.preset={name}"])
    load_config(None, sets=[
        f"protocol.rate_hz={paper.CONTROL_HZ}", f"protocol.s_max_g={paper.S_MAX_G}",
        f"safety.w_min_mm={paper.W_MIN_MM}", f"agents.pi.setpoint_offset_pa={paper.SETPOINT_OFFSET_PA}",
        f"protocol.p_init_window_pa=[{-paper.P_INIT_WINDOW_PA / 2}, {paper.P_INIT_WINDOW_PA / 2}]",
        f"protocol.squeeze_speed_mm_s={paper.SQUEEZE_SPEED_MM_S}", f"agents.act.chunk_size={paper.ACT_CHUNK}",
        f"agents.manual.trial_s={paper.MANUAL_TRIAL_S}", f"agents.manual.people={paper.MANUAL_PEOPLE}",
        f"agents.constant.speed_mm_s={paper.PI_CLOSING_SPEED_MM_S}",
        f"protocol.max_duration_s={max(60.0, paper.PI_TRIAL_DURATION_S)}",
    ])
    for speed in paper.CONSTANT_SPEEDS_MM_S:
        load_config(None, sets=[f"agents.constant.speed_mm_s={speed}"])
    # the paper rig's camera size (340 x 480) fits the simulated and the real camera alike
    load_config(None, sets=["rig.camera.height=340", "rig.camera.width=480"])


def test_collect_with_a_bad_rate_exits_2_and_creates_nothing(tmp_path):
    out = tmp_path / "h4" / "x"
    r = subprocess.run([sys.executable, "-m", "squeezelab", "collect", "--agent", "pi", "--trials", "1",
                        "--out", str(out), "--set", "protocol.rate_hz=1e9"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == "config error: command line: protocol.rate_hz = 1e+09 is out of range: allowed 1 <= x <= 1000"
    assert list(tmp_path.iterdir()) == []
    r = subprocess.run([sys.executable, "-m", "squeezelab", "config", "show", "--set", "agents.pi.kp_mm_pa=nan"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == "config error: command line: agents.pi.kp_mm_pa = nan is not a finite number: allowed 0 <= x <= 0.1"
