"""``squeezelab devices``: every device probed in parallel, quickly, with hints; the probe contract."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest

from fakes.fake_kern import FakeKernScale
from squeezelab.cli import main
from squeezelab.cli.devices import hint_for, probe_real
from squeezelab.clock import RealtimeClock
from squeezelab.config import load_config
from squeezelab.devices import DeviceError, DeviceStatus, MissingExtra
from squeezelab import registry

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "data" / "rigs" / "paper.toml"
KINDS = list(registry.KINDS)


def run_cli(*args: str, timeout: float = 60.0) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.perf_counter()
    # stdin is not a terminal: the person driver (who answers prompts) is then not ready either
    proc = subprocess.run([sys.executable, "-m", "squeezelab", "devices", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, stdin=subprocess.DEVNULL)
    return proc, time.perf_counter() - t0


def test_paper_rig_with_nothing_plugged_in(tmp_path: Path) -> None:
    # The paper rig's placeholders, with the serial ports pointed where nothing can be.
    proc, elapsed = run_cli("--config", str(PAPER), "--json", "--timeout", "2",
                            "--set", f"rig.scale.port={tmp_path}/ttyUSB1",
                            "--set", f"rig.tactile.port={tmp_path}/ttyACM0")
    assert proc.returncode == 1, proc.stderr             # 1: some device is missing
    assert elapsed < 15.0                                # probed in parallel, each bounded (2 s + 1 s grace)
    rows = json.loads(proc.stdout)
    assert [r["kind"] for r in rows] == KINDS
    assert not any(r["connected"] or r["ok"] for r in rows)
    assert all(r["hint"] for r in rows)                  # every missing device says what to do
    by = {r["kind"]: r for r in rows}
    assert "no such port" in by["scale"]["hint"] and "no such port" in by["tactile"]["hint"]
    assert by["pressure"]["driver"] == "ble" and by["pressure"]["where"] == "EB:9D:08:1A:E8:FD"
    assert by["hand"]["driver"] == "person" and "terminal" in by["hand"]["hint"]


def test_paper_rig_table_as_shipped() -> None:
    proc, elapsed = run_cli("--config", str(PAPER))
    assert proc.returncode == 1
    assert elapsed < 15.0
    out = proc.stdout
    assert f"/{len(KINDS)} ready" in out
    for kind in KINDS:
        assert f"{kind}:" in out                        # one hint line per device that is not ready


def test_unset_host_is_reported_not_contacted(tmp_path: Path) -> None:
    """The shipped paper rig leaves rig.arm.host unset: devices says so and probes nothing there;
    collect refuses in one line (exit 2) before anything connects."""
    cfg = load_config(PAPER)
    assert cfg.rig.arm.host is None and cfg.rig.unset_settings() == ["rig.arm.host"]
    proc, _ = run_cli("--config", str(PAPER), "--json", "--timeout", "1")
    by = {r["kind"]: r for r in json.loads(proc.stdout)}
    assert by["arm"]["state"] == "not set" and not by["arm"]["ok"]
    assert by["arm"]["hint"] == f"rig.arm.host is not set in {PAPER}: fill it in"
    proc = subprocess.run([sys.executable, "-m", "squeezelab", "collect", "--config", str(PAPER), "--trials", "1",
                           "--out", str(tmp_path / "out"), "--quiet"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert f"rig.arm.host is not set in {PAPER}" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").glob("episode_*"))


def test_simulated_rig_is_all_ready() -> None:
    proc, elapsed = run_cli("--json")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = {r["kind"]: r for r in json.loads(proc.stdout)}
    assert list(rows) == KINDS
    assert all(r["state"] == "simulated" and r["connected"] for r in rows.values())
    cfg = load_config(None)
    assert rows["pressure"]["rate_hz"] == pytest.approx(cfg.sim.devices.pressure.rate_hz, rel=0.2)
    assert rows["tactile"]["rate_hz"] == pytest.approx(cfg.sim.devices.tactile.rate_hz, rel=0.2)
    assert rows["gripper"]["rate_hz"] == pytest.approx(cfg.sim.devices.gripper.rate_hz, rel=0.2)
    assert cfg.sim.devices.scale.rate_min_hz * 0.7 <= rows["scale"]["rate_hz"] <= cfg.sim.devices.scale.rate_max_hz * 1.3
    assert elapsed < 15.0


def test_a_real_scale_among_simulated_devices(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with FakeKernScale(rate_hz=10.0, weight=lambda: 12.5) as fake:
        toml = tmp_path / "rig.toml"
        toml.write_text(f'[rig.scale]\ndriver = "kern"\nport = "{fake.port}"\n[rig.camera]\ndriver = "none"\n')
        code = main(["devices", "--config", str(toml), "--json", "--timeout", "2"])
    rows = {r["kind"]: r for r in json.loads(capsys.readouterr().out)}
    assert code == 0
    assert rows["scale"]["state"] == "connected" and rows["scale"]["rate_hz"] > 3
    assert rows["camera"]["state"] == "not used"
    assert rows["pressure"]["state"] == "simulated"


def test_bad_config_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[rig.scale]\ndriver = "kern"\nbaud = 1234\n')
    assert main(["devices", "--config", str(bad)]) == 2


# ---------------------------------------------------------------------------
# The probe contract, with stand-in driver modules
# ---------------------------------------------------------------------------


def use_probe(monkeypatch: pytest.MonkeyPatch, kind: str, driver: str, probe: str) -> None:
    """Register ``probe`` ("module:function") for the driver, for this test only."""
    spec = registry.spec(kind, driver)
    new = dataclasses.replace(spec, probe=probe)
    monkeypatch.setitem(registry._BY_KIND[kind], driver, new)
    monkeypatch.setitem(registry._BY_CLASS, spec.config, new)


def install(monkeypatch: pytest.MonkeyPatch, name: str, **attrs) -> str:
    mod = types.ModuleType(name)
    for k, v in attrs.items():
        setattr(mod, k, v)
    monkeypatch.setitem(sys.modules, name, mod)
    return name


async def test_probe_contract_edge_cases(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = load_config(PAPER, sets=["rig.arm.host=127.0.0.1"])
    clock = RealtimeClock()

    async def hangs(cfg, clock, timeout):
        await asyncio.sleep(3600)

    async def raises(cfg, clock, timeout):
        raise DeviceError("the gripper said no", hint="do the thing")

    async def crashes(cfg, clock, timeout):
        raise PermissionError(13, "Permission denied")

    async def wrong_type(cfg, clock, timeout):
        return {"connected": True}

    async def fine(cfg, clock, timeout):
        return DeviceStatus(kind="?", driver="?", connected=True, rate_hz=20.0)

    cases = {
        "tests_fake_noprobe": ({}, "no probe"),
        "tests_fake_hangs": ({"probe": hangs}, "no answer"),
        "tests_fake_raises": ({"probe": raises}, "absent"),
        "tests_fake_crashes": ({"probe": crashes}, "error"),
        "tests_fake_wrong": ({"probe": wrong_type}, "error"),
        "tests_fake_fine": ({"probe": fine}, "connected"),
    }
    for name, (attrs, state) in cases.items():
        install(monkeypatch, name, **attrs)
        use_probe(monkeypatch, "gripper", "schunk", f"{name}:probe")
        t0 = time.perf_counter()
        row = await probe_real("gripper", cfg, clock, timeout=0.3)
        assert row.state == state, (name, row)
        assert time.perf_counter() - t0 < 3.0
        assert row.status.kind == "gripper" and row.status.driver == "schunk"
        assert row.ok == (state == "connected")
        if not row.ok:
            assert row.status.hint

    # A module that does not exist yet, and one whose SDK is missing.
    use_probe(monkeypatch, "arm", "ur3", "squeezelab.drivers.not_written_yet:probe")
    row = await probe_real("arm", cfg, clock, timeout=0.3)
    assert row.state == "not implemented" and row.status.where == "127.0.0.1"

    class Finder:
        def find_spec(self, fullname, path=None, target=None):
            if fullname == "tests_fake_sdk_user":
                raise ModuleNotFoundError("No module named 'rtde_control'", name="rtde_control")
            return None

    monkeypatch.setattr(sys, "meta_path", [Finder(), *sys.meta_path])
    use_probe(monkeypatch, "arm", "ur3", "tests_fake_sdk_user:probe")
    row = await probe_real("arm", cfg, clock, timeout=0.3)
    assert row.state == "absent" and row.status.hint == "pip install 'squeezelab[ur]'"


def test_hints_for_raw_errors() -> None:
    assert "dialout" in hint_for(PermissionError(13, "Permission denied"))
    assert "libusb" in hint_for(OSError("libusb-1.0.so.0: cannot open shared object file"))
    assert "unreachable" in hint_for(OSError(113, "No route to host"))
    assert "refuses" in hint_for(ConnectionRefusedError(111, "refused"))
    assert hint_for(MissingExtra("ur3", "rtde_control", "ur")) == "pip install 'squeezelab[ur]'"


def test_hints_and_cells_print_brackets_as_they_are() -> None:
    """A hint such as pip install 'squeezelab[ur]' is text, not rich markup: the extra's name must show."""
    from rich.console import Console

    from squeezelab.cli.devices import Row, hints, table

    rows = [Row(DeviceStatus(kind="arm", driver="ur3", where="[::1]:30004", detail="no module [rtde_control]",
                             hint="pip install 'squeezelab[ur]'"), "error")]
    con = Console(record=True, width=200)
    for line in hints(rows, verbose=True):
        con.print(line)
    con.print(table(rows, "rig"))
    out = con.export_text()
    assert "pip install 'squeezelab[ur]'" in out
    assert "no module [rtde_control]" in out
    assert "[::1]:30004" in out


def test_the_docs_list_every_registered_driver() -> None:
    """docs/real-rig.md holds the registry's table of drivers as it is (regenerate it with
    ``python -m squeezelab.registry``)."""
    text = (ROOT / "docs" / "real-rig.md").read_text(encoding="utf-8")
    assert registry.markdown_table() in text, "run: python -m squeezelab.registry --write docs/real-rig.md"
