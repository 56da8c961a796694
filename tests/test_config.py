"""Config: shipped rigs load, errors are one line naming the key and the file, exit code 2."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import pytest

from squeezelab.cli import main
from squeezelab.config import (
    BottleCfg, Config, ConfigError, config_from_json, default_rig_path, load_config, shipped_rig,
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
                                 "gripper": "schunk", "arm": "ur3", "trigger": "gello"}
    assert cfg.rig.realtime
    assert (cfg.rig.camera.height, cfg.rig.camera.width) == (340, 480)


def test_shipped_bottle_preset_equals_the_model_defaults():
    text = (default_rig_path().parent.parent / "bottles" / "condiment-xanthan.toml").read_text()
    assert BottleCfg.model_validate(tomllib.loads(text)) == BottleCfg()


@pytest.mark.parametrize("body, needle", [
    ('[rig.scale]\ndriver = "sim"\nbaud = 9600\n', "unknown key 'rig.scale.baud'"),
    ('[protocol]\nrate_hz = -3\n', "protocol.rate_hz"),
    ('[protocol]\nrate_hz = "fast"\n', "protocol.rate_hz"),
    ('[protocol\nrate_hz = 1\n', "not valid TOML"),
    ('[rig.scale]\ndriver = "kernn"\n', "unknown driver 'kernn'"),
    ('[rig.pressure]\ndriver = "ble"\n', "address"),
    ('[sim.bottle]\npreset = "honey"\n', "unknown preset 'honey'"),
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
    bad = tmp_path / "bad.toml"
    bad.write_text("[rig.scale]\ndriver = \"sim\"\nbaud = 1\n")
    r = subprocess.run([sys.executable, "-m", "squeezelab", "config", "show", "--config", str(bad)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "rig.scale.baud" in r.stderr and str(bad) in r.stderr
    assert "Traceback" not in r.stderr
