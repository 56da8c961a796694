"""The bottle preset library (data/bottles/): every preset loads by name and by path, says where its
values come from, describes the liquid it names, and runs the protocol to an empty bottle."""

from __future__ import annotations

import asyncio
import tomllib
from pathlib import Path

import pytest

from squeezelab.config import ConfigError, bottle_presets, load_config

BOTTLES = Path(__file__).parents[1] / "data" / "bottles"
PRESETS = bottle_presets()


def test_the_library_has_several_sizes_walls_and_liquids():
    assert len(PRESETS) >= 5
    cfgs = {p: load_config(None, sets=[f"sim.bottle.preset={p}"]).sim.bottle for p in PRESETS}
    assert len({round(b.volume_ml) for b in cfgs.values()}) >= 3
    assert len({b.diameter_mm for b in cfgs.values()}) >= 3
    assert len({b.wall_compliance_ml_kpa for b in cfgs.values()}) >= 3
    liquids = [b.liquid for b in cfgs.values()]
    # Newtonian viscous (honey-like), shear-thinning with a yield stress (ketchup, mayonnaise), thinner ones.
    assert any(l.flow_index == 1.0 and l.yield_stress_pa == 0.0 and 2.0 <= l.consistency_pa_sn <= 10.0 for l in liquids)
    assert sum(1 for l in liquids if l.flow_index < 0.5 and l.yield_stress_pa >= 15.0) >= 2
    assert any(l.yield_stress_pa < 10.0 and l.flow_index < 1.0 for l in liquids)


@pytest.mark.parametrize("name", PRESETS)
def test_preset_loads_by_name_and_by_path_alike(name, tmp_path):
    by_name = load_config(None, sets=[f"sim.bottle.preset={name}"])
    rig = tmp_path / "rig.toml"
    rig.write_text(f'[sim.bottle]\npreset = "{BOTTLES / (name + ".toml")}"\n', encoding="utf-8")
    by_path = load_config(rig)
    a, b = by_name.sim.bottle.model_dump(), by_path.sim.bottle.model_dump()
    a.pop("preset"), b.pop("preset")
    assert a == b
    # The grasp follows the bottle.
    assert by_name.grasp_width_mm == pytest.approx(by_name.sim.bottle.diameter_mm + by_name.protocol.grasp_clearance_mm)


@pytest.mark.parametrize("name", PRESETS)
def test_preset_names_itself_and_says_where_its_values_come_from(name):
    path = BOTTLES / f"{name}.toml"
    text = path.read_text(encoding="utf-8")
    assert tomllib.loads(text)["preset"] == name
    if name != "condiment-xanthan":     # the default: the paper-calibrated set (tests/test_config.py)
        assert "Where the values come from" in text
        assert "Liquid:" in text and "Bottle:" in text


def test_unknown_preset_is_one_line():
    with pytest.raises(ConfigError, match="unknown preset"):
        load_config(None, sets=["sim.bottle.preset=nope"])


def test_a_bad_preset_file_is_named_with_its_own_key(tmp_path):
    """A wrong value or key inside a preset file names the file and the file's key, wherever the
    preset is loaded from (a rig config, --set, or a generalisation's preset list)."""
    from squeezelab.config import with_bottle_preset

    neg = tmp_path / "neg.toml"
    neg.write_text("diameter_mm = -3\n", encoding="utf-8")
    nested = tmp_path / "nested.toml"
    nested.write_text("[bottle]\ndiameter_mm = 60\n", encoding="utf-8")
    rig = tmp_path / "rig.toml"
    rig.write_text('[sim.bottle]\npreset = "nested.toml"\n', encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_config(None, sets=[f"sim.bottle.preset={neg}"])
    assert str(e.value) == f"command line: bottle preset {str(neg)!r}: diameter_mm = -3 is out of range: allowed 0 < x <= 500"
    with pytest.raises(ConfigError) as e:
        load_config(rig)
    assert str(e.value).endswith("bottle preset 'nested.toml': unknown key 'bottle'") and "rig.toml" in str(e.value)
    with pytest.raises(ConfigError, match=r"bottle preset '.*neg.toml': diameter_mm = -3 is out of range: allowed 0 < x <= 500"):
        with_bottle_preset(load_config(None), str(neg))


@pytest.mark.parametrize("name", PRESETS)
def test_refill_check_finds_each_bottle_empty(name, tmp_path):
    # The current (paper) settings are enough for this: the check is the protocol's, not the tune's.
    from squeezelab.agents.registry import make_agent

    from squeezelab.session import run_collection

    cfg = load_config(None, overrides={"rig.camera": {"driver": "none"}}, sets=[f"sim.bottle.preset={name}"])
    outcome = asyncio.run(run_collection(cfg, make_agent("pi", cfg), tmp_path / "run", trials=40, bottles=1,
                                         console=None, live=False))
    assert outcome.status.bottles_done == 1
    assert outcome.status.trials_done >= 2
