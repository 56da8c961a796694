"""Config: shipped rigs load, errors are one line naming the key and the file, exit code 2."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import pytest

from squeezelab.cli import main
from squeezelab import registry
from squeezelab.config import (
    BottleConfig, Config, ConfigError, RigConfig, bottle_presets, config_from_json, default_rig_path, load_config,
    shipped_rig,
)


def test_the_default_is_the_simulated_rig():
    cfg = load_config(None)
    assert cfg.rig.all_sim and not cfg.rig.realtime
    assert cfg.protocol.rate_hz == 15.0 and cfg.protocol.s_max_g == 25.0
    assert cfg.safety.w_min_mm == 20.0 and cfg.agents.pi.setpoint_offset_pa == 1200.0
    assert default_rig_path().name == "sim.toml"


def test_paper_rig_names_real_drivers_and_runs_in_real_time():
    cfg = load_config(shipped_rig("paper"))
    assert cfg.rig.drivers() == {"pressure": "ble", "scale": "kern", "tactile": "magtouch", "camera": "realsense",
                                 "gripper": "schunk", "arm": "ur3", "trigger": "gello", "hand": "person"}
    assert cfg.rig.realtime and not cfg.rig.all_sim
    assert cfg.grasp_width_mm == 64.5          # the paper rig knows its bottle: 64 mm + the clearance
    assert (cfg.rig.camera.height, cfg.rig.camera.width) == (340, 480)


def test_shipped_bottle_preset_equals_the_model_defaults():
    text = (default_rig_path().parent.parent / "bottles" / "condiment-xanthan.toml").read_text()
    assert BottleConfig.model_validate(tomllib.loads(text)) == BottleConfig()


@pytest.mark.parametrize("body, needle", [
    ('[rig.scale]\ndriver = "sim"\nbaud = 9600\n', "unknown key 'rig.scale.baud'"),
    ('[protocol]\nrate_hz = -3\n', "protocol.rate_hz"),
    ('[protocol]\nrate_hz = "fast"\n', "protocol.rate_hz"),
    ('[protocol\nrate_hz = 1\n', "not valid TOML"),
    ('[rig.scale]\ndriver = "kernn"\n', "unknown driver 'kernn'"),
    ('[rig.pressure]\ndriver = "ble"\n', "address"),
    ('[sim.bottle]\npreset = "honey"\n', "unknown preset 'honey' (known: condiment-xanthan"),
    ('[sim.bottle]\npreset = "nowhere/honey.toml"\n', "no such bottle preset file"),
    ('[protocol]\ngrasp_width_mm = 70.0\n', "would not touch the 64 mm bottle"),
    ('[protocol]\ngrasp_width_mm = 60.0\n', "would crush the 64 mm bottle"),
    ('[sim.bottle]\ndiameter_mm = 18.0\n', "must be wider than safety.w_min_mm"),
    ('[rig.trigger]\ndriver = "gelo"\n', "unknown driver 'gelo'"),
    ('[agents.teleop]\noperator = "keyboard"\n', "it is now rig.trigger.driver"),
    ('[rig]\nclock = "virtual"\n[rig.trigger]\ndriver = "keyboard"\n', "nobody in the loop"),
    ('[rig]\nclock = "virtual"\n[rig.scale]\ndriver = "kern"\n', "virtual"),
])
def test_bad_configs_fail_with_one_line_naming_key_and_file(tmp_path, body, needle):
    p = tmp_path / "rig.toml"
    p.write_text(body)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert needle in msg and str(p) in msg and "\n" not in msg


def test_cli_flags_override_the_file_and_set_is_validated(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text("seed = 3\n[protocol]\nrate_hz = 10.0\n")
    cfg = load_config(p, overrides={"seed": 9}, sets=["protocol.s_max_g=12.5", "rig.camera.driver=none"])
    assert cfg.seed == 9 and cfg.protocol.rate_hz == 10.0 and cfg.protocol.s_max_g == 12.5
    assert cfg.rig.camera.driver == "none"
    with pytest.raises(ConfigError, match="command line: unknown key 'protocol.nope'"):
        load_config(p, sets=["protocol.nope=1"])
    with pytest.raises(ConfigError, match="expected section.key=value"):
        load_config(p, sets=["protocol.rate_hz"])


def test_config_round_trips_through_json_and_toml(tmp_path):
    cfg = load_config(shipped_rig("paper"))
    assert config_from_json(cfg.to_json()) == cfg
    p = tmp_path / "shown.toml"
    p.write_text(cfg.to_toml())
    assert load_config(p) == cfg


def test_config_show_and_exit_code_2(tmp_path, capsys):
    assert main(["config", "show"]) == 0
    out = capsys.readouterr().out
    assert "[rig.pressure]" in out and 'driver = "sim"' in out
    # the registry's drivers for each device, and the grasp as the bottle makes it
    assert "# driver: sim | ble\n[rig.pressure]" in out and "sim-operator | gello | sim | keyboard | none" in out
    assert "grasp_clearance_mm = 64.5 mm" in out
    bad = tmp_path / "bad.toml"
    bad.write_text("[rig.scale]\ndriver = \"sim\"\nbaud = 1\n")
    r = subprocess.run([sys.executable, "-m", "squeezelab", "config", "show", "--config", str(bad)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "rig.scale.baud" in r.stderr and str(bad) in r.stderr
    assert "Traceback" not in r.stderr


# ---------------------------------------------------------------------------
# The driver registry: one place lists the drivers; the config, the rig and `devices` read it
# ---------------------------------------------------------------------------


def test_every_kind_is_a_union_of_its_registered_drivers():
    assert tuple(k for k in RigConfig.model_fields if k in registry.KINDS) == registry.KINDS
    for kind in registry.KINDS:
        specs = registry.drivers(kind)
        assert sum(s.default for s in specs.values()) == 1
        default = registry.default_driver(kind)
        assert isinstance(getattr(Config().rig, kind), default.config) and default.simulated
        for name, spec in specs.items():
            assert spec.config.model_fields["driver"].default == name
            cfg = load_config(None, sets=[f"rig.{kind}.driver={name}"] + (
                ['rig.pressure.address="AA:BB:CC:DD:EE:FF"'] if name == "ble" else []))
            assert isinstance(getattr(cfg.rig, kind), spec.config) and registry.spec_of(getattr(cfg.rig, kind)) is spec
            assert spec.real == (spec.used and not spec.simulated)
            if spec.real:
                assert spec.probe is not None, f"{kind}/{name} registers no probe"
    assert {"sim", "sim-operator", "keyboard", "gello", "none"} == set(registry.drivers("trigger"))
    assert {"sim", "person"} == set(registry.drivers("hand"))


def test_reading_the_config_imports_no_driver_sdk():
    code = ("import sys; import squeezelab.config as c; c.load_config(c.shipped_rig('paper')); "
            "print(sorted(m for m in ('bleak', 'serial', 'dynamixel_sdk', 'pyrealsense2', 'pymodbus', 'rtde_control', "
            "'squeezelab.drivers.ur3', 'squeezelab.sim.devices') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"


FAKE_CONFIG = '''
from typing import Literal
from squeezelab.registry import register_driver
from squeezelab.settings import PositiveFloat, Strict


@register_driver("scale", device="squeezelab.drivers.toyscale:ToyScale", probe="squeezelab.drivers.toyscale:probe",
                 extra="toy")
class ToyScaleConfig(Strict):
    """A toy scale that always weighs the same."""

    driver: Literal["toy"] = "toy"
    grams: float = 1.5
    stale_after_s: PositiveFloat = 1.5
'''

FAKE_CONFIG_NO_SDK = '''

@register_driver("scale", device="squeezelab.drivers.toyscale_sdk:SdkScale", probe="squeezelab.drivers.toyscale_sdk:probe",
                 extra="toy")
class SdkScaleConfig(Strict):
    """A scale whose SDK is not installed."""

    driver: Literal["toy-sdk"] = "toy-sdk"
'''


def test_a_new_driver_is_one_folder(tmp_path):
    """A driver added as two files in the drivers' folder (config + device) is known to the config,
    built by the rig and probed by `squeezelab devices`, with no edit anywhere else; its missing SDK
    is the one-line hint."""
    folder = tmp_path / "more_drivers"
    folder.mkdir()
    (folder / "toyscale_config.py").write_text(FAKE_CONFIG + FAKE_CONFIG_NO_SDK)
    (folder / "toyscale_sdk.py").write_text("import toy_sdk_that_is_not_installed\n")
    (folder / "toyscale.py").write_text(
        "import asyncio\n"
        "from squeezelab.devices import DeviceStatus, Scale, ScaleReading\n"
        "class ToyScale(Scale):\n"
        "    driver = 'toy'\n"
        "    def __init__(self, cfg, clock):\n"
        "        super().__init__(clock, cfg.stale_after_s)\n"
        "        self.cfg = cfg\n"
        "    async def run(self):\n"
        "        while True:\n"
        "            self.weight.publish(ScaleReading(self.cfg.grams, True), self.clock.now())\n"
        "            await self.clock.sleep(0.25)\n"
        "    async def tare(self):\n"
        "        return None\n"
        "async def probe(cfg, clock, timeout):\n"
        "    return DeviceStatus(kind='scale', driver='toy', where='the desk', connected=True, detail=f'{cfg.grams} g')\n")
    code = f"""
import asyncio, sys
import squeezelab.drivers
squeezelab.drivers.__path__.append({str(folder)!r})
from squeezelab.cli import main
from squeezelab.clock import RealtimeClock
from squeezelab.config import load_config
from squeezelab.rig import build_rig
cfg = load_config(None, sets=["rig.scale.driver=toy", "rig.scale.grams=2.5"])
rig = build_rig(cfg, RealtimeClock(switch_interval_s=None))
print(type(rig.scale).__name__, rig.scale.cfg.grams, cfg.rig.realtime)
assert main(["collect", "--set", "rig.scale.driver=toy-sdk", "-q", "--out", "never"]) == 1
sys.exit(main(["devices", "--set", "rig.scale.driver=toy", "--json"]))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ToyScale 2.5 True")
    assert '"driver": "toy"' in r.stdout and '"the desk"' in r.stdout
    assert "pip install 'squeezelab[toy]'" in r.stderr and "toy_sdk_that_is_not_installed" in r.stderr


# ---------------------------------------------------------------------------
# The grasp follows the bottle; bottle presets by name or by path
# ---------------------------------------------------------------------------


def test_the_grasp_follows_the_bottle():
    cfg = load_config(None)
    assert cfg.protocol.grasp_width_mm is None and cfg.grasp_width_mm == 64.5      # 64 mm + 0.5 mm
    small = load_config(None, sets=["sim.bottle.diameter_mm=50"])
    assert small.grasp_width_mm == 50.5
    assert load_config(None, sets=["protocol.grasp_clearance_mm=1.0"]).grasp_width_mm == 65.0
    assert load_config(None, sets=["protocol.grasp_width_mm=63.0"]).grasp_width_mm == 63.0
    # The 64.5 mm that used to be fixed does not hold a 50 mm bottle: one line, naming the key.
    with pytest.raises(ConfigError) as e:
        load_config(None, sets=["sim.bottle.diameter_mm=50", "protocol.grasp_width_mm=64.5"])
    assert str(e.value) == ("command line: protocol.grasp_width_mm = 64.5 mm would not touch the 50 mm bottle "
                            "(sim.bottle.diameter_mm): at most 53 mm, or leave it unset to follow the bottle")
    with pytest.raises(ConfigError, match="open_width_mm"):
        load_config(None, sets=["sim.bottle.diameter_mm=85"])


def test_teleop_mapping_starts_from_the_bottle_grasp():
    from squeezelab.sim.keyboard import KeyboardOperator

    op = KeyboardOperator(load_config(None, sets=["sim.bottle.diameter_mm=50"]))
    assert op.target_width() == 50.5 and op.w_min == 20.0


def _bottle_file(tmp_path, diameter=52.0):
    text = (default_rig_path().parent.parent / "bottles" / "condiment-xanthan.toml").read_text()
    p = tmp_path / "mybottle.toml"
    p.write_text(text.replace("diameter_mm = 64.0", f"diameter_mm = {diameter}").replace(
        'preset = "condiment-xanthan"', 'preset = "mine"'))
    return p


def test_bottle_presets_by_name_or_path_from_the_file_and_the_command_line(tmp_path):
    assert "condiment-xanthan" in bottle_presets()
    _bottle_file(tmp_path)
    rig = tmp_path / "rig.toml"
    rig.write_text('[sim.bottle]\npreset = "mybottle.toml"\nvolume_ml = 300.0\n')      # relative to the file
    cfg = load_config(rig)
    assert cfg.sim.bottle.diameter_mm == 52.0 and cfg.sim.bottle.volume_ml == 300.0 and cfg.grasp_width_mm == 52.5
    # From --set: by path (relative to the working folder) or by name; it replaces the file's bottle.
    cfg = load_config(None, sets=[f"sim.bottle.preset={tmp_path / 'mybottle.toml'}", "sim.bottle.fill_g=200"])
    assert cfg.sim.bottle.diameter_mm == 52.0 and cfg.sim.bottle.fill_g == 200.0
    back = load_config(rig, sets=["sim.bottle.preset=condiment-xanthan"])
    assert back.sim.bottle == BottleConfig()
    with pytest.raises(ConfigError) as e:
        load_config(None, sets=["sim.bottle.preset=does-not-exist"])
    assert str(e.value).startswith("command line: sim.bottle.preset: unknown preset 'does-not-exist' "
                                   "(known: condiment-xanthan")
    with pytest.raises(ConfigError, match="no such bottle preset file"):
        load_config(None, sets=[f"sim.bottle.preset={tmp_path / 'nope.toml'}"])


def test_unknown_preset_on_the_command_line_exits_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "squeezelab", "config", "show", "--set", "sim.bottle.preset=does-not-exist"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert "unknown preset 'does-not-exist'" in r.stderr and "condiment-xanthan" in r.stderr


def test_who_is_in_the_loop_sets_the_clock():
    keyboard = load_config(None, sets=["rig.trigger.driver=keyboard"])
    assert keyboard.rig.all_sim and keyboard.rig.realtime                 # simulated, but a person in the loop
    person = load_config(None, sets=["rig.hand.driver=person"])
    assert not person.rig.realtime_for(["pressure", "scale", "tactile", "gripper", "arm"])
    assert person.rig.realtime_for(["pressure", "hand"])                   # the manual trials wait for a person
    assert not person.rig.simulated(["pressure", "hand"])


def test_toml_writer_is_its_own_module():
    from squeezelab.toml_writer import dump_toml

    text = dump_toml({"a": 1, "t": {"b": "x", "none": None, "u": {"c": [1.5, True]}}})
    assert tomllib.loads(text) == {"a": 1, "t": {"b": "x", "u": {"c": [1.5, True]}}}


def test_nobody_asks_whether_a_device_is_simulated_by_its_driver_name():
    """Who squeezes and what is simulated come from the registry, not from `driver == "sim"` branches."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for path in [*sorted((root / "squeezelab" / "cli").glob("*.py")), root / "squeezelab" / "reproduce.py",
                 root / "squeezelab" / "rig.py", root / "squeezelab" / "session.py"]:
        text = path.read_text(encoding="utf-8")
        for needle in ('== "sim"', '!= "sim"', '("sim", "none")', "plug_operator", "plug_people"):
            assert needle not in text, f"{path.name}: {needle}"


def test_a_driver_name_is_registered_once():
    from typing import Literal

    from squeezelab.settings import Strict

    class AnotherKern(Strict):
        driver: Literal["kern"] = "kern"

    with pytest.raises(ValueError, match="registered twice"):
        registry.register_driver("scale", device="x:Y")(AnotherKern)
    with pytest.raises(ValueError, match="no device kind 'laser'"):
        registry.register_driver("laser", device="x:Y")
    assert registry.spec("scale", "kern").config.__name__ == "KernScaleConfig"      # unchanged
