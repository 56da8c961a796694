"""``squeezelab calibrate-trigger``: measure the Gello trigger's released and squeezed angles.

The operator releases the trigger and presses Enter, then squeezes it fully
and presses Enter; each time the command takes the median of a burst of
Present Position reads.  The two angles are written into the rig config's
``[rig.trigger]`` table as ``open_deg`` and ``closed_deg`` -- only those two
values change; every other line of the file (comments, order, spacing) is
kept as it was.
"""

from __future__ import annotations

import os
import re
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Optional

import typer

from squeezelab.cli import app, console
from squeezelab.config import ConfigError, load_config
from squeezelab.drivers.gello_trigger_config import GelloTriggerConfig
from squeezelab.devices import DeviceError

#: Smallest travel (degrees) that counts as a real squeeze.
MIN_TRAVEL_DEG = 3.0

_HEADER = re.compile(r"^\s*\[\s*rig\s*\.\s*trigger\s*\]\s*(#.*)?$")
_ANY_HEADER = re.compile(r"^\s*\[")


def set_trigger_angles(text: str, open_deg: float, closed_deg: float, source: str = "config") -> str:
    """``text`` with ``open_deg``/``closed_deg`` of ``[rig.trigger]`` set; nothing else changes.

    A key that is missing is added after the table's last key.  A config
    without a ``[rig.trigger]`` table is a :class:`ConfigError` (the rig's
    trigger section is edited, never invented).
    """
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if _HEADER.match(ln)), None)
    if start is None:
        raise ConfigError(f"{source}: no [rig.trigger] table to write the angles into; "
                          f"add open_deg = {open_deg:.2f} and closed_deg = {closed_deg:.2f} by hand")
    end = next((i for i in range(start + 1, len(lines)) if _ANY_HEADER.match(lines[i])), len(lines))
    values = {"open_deg": f"{open_deg:.2f}", "closed_deg": f"{closed_deg:.2f}"}
    last_key = start
    for i in range(start + 1, end):
        m = re.match(r"^(\s*)([A-Za-z0-9_-]+)(\s*=\s*)([^#\r\n]*?)(\s*(?:#.*)?)(\r?\n)?$", lines[i])
        if not m:
            continue
        last_key = i
        key = m.group(2)
        if key in values:
            eol = m.group(6) or ""
            lines[i] = f"{m.group(1)}{key}{m.group(3)}{values.pop(key)}{m.group(5)}{eol}"
    if values:
        newline = "\r\n" if lines[last_key].endswith("\r\n") else "\n"
        if not lines[last_key].endswith(("\n", "\r\n")):
            lines[last_key] += newline
        added = [f"{k} = {v}{newline}" for k, v in values.items()]
        lines[last_key + 1:last_key + 1] = added
    return "".join(lines)


def _ask(prompt: str) -> None:
    """Show ``prompt`` and wait for Enter on stdin (EOF aborts)."""
    console.print(prompt, highlight=False)
    line = sys.stdin.readline()
    if line == "":
        raise KeyboardInterrupt


def _measure(reader, samples: int) -> tuple[float, float]:
    """(median angle, spread) in degrees over ``samples`` good reads."""
    from squeezelab.drivers.gello_trigger import counts_to_deg

    good: list[float] = []
    failures: list[str] = []
    for _ in range(samples * 3):
        counts, failure, _ = reader.read_counts()
        if counts is None:
            failures.append(failure or "comm failure")
        else:
            good.append(counts_to_deg(counts))
            if len(good) >= samples:
                break
    if len(good) < max(1, samples // 2):
        raise DeviceError(f"only {len(good)} of {samples} trigger reads succeeded ({', '.join(sorted(set(failures)))})",
                          "check the cable and the servo's power, then run the calibration again")
    return statistics.median(good), max(good) - min(good)


def _write_atomically(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=str(path.parent))
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@app.command("calibrate-trigger")
def calibrate_trigger(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="the rig config (TOML) to read and update"),
    samples: int = typer.Option(25, "--samples", min=1, max=1000, help="reads averaged (median) per position"),
) -> None:
    """Measure the Gello trigger's released and squeezed angles; write open_deg/closed_deg into the config."""
    if config is None:
        raise ConfigError("calibrate-trigger writes into a rig config: give it with --config FILE")
    cfg = load_config(config)
    t = cfg.rig.trigger
    if not isinstance(t, GelloTriggerConfig):
        raise ConfigError(f"{config}: rig.trigger.driver is {t.driver!r}; calibrate-trigger needs the 'gello' trigger")
    cfg.require_settings(["trigger"])
    text = config.read_text(encoding="utf-8")
    set_trigger_angles(text, t.open_deg, t.closed_deg, str(config))      # fail before asking the operator anything

    from squeezelab.drivers.gello_trigger import MODELS, DynamixelReader

    reader = DynamixelReader(t.port, t.baud, t.servo_id)
    model = reader.open()
    console.print(f"Trigger: {MODELS.get(model, f'model {model}')} on {t.port}, id {t.servo_id}.", highlight=False)
    try:
        _ask("Release the trigger completely, then press Enter.")
        open_deg, open_spread = _measure(reader, samples)
        console.print(f"  released: {open_deg:.2f} deg (spread {open_spread:.2f})", highlight=False)
        _ask("Squeeze the trigger fully and hold it, then press Enter.")
        closed_deg, closed_spread = _measure(reader, samples)
        console.print(f"  squeezed: {closed_deg:.2f} deg (spread {closed_spread:.2f})", highlight=False)
    finally:
        reader.close()
    if abs(closed_deg - open_deg) < MIN_TRAVEL_DEG:
        raise DeviceError(
            f"the trigger hardly moved ({open_deg:.2f} deg released, {closed_deg:.2f} deg squeezed); nothing written",
            "squeeze all the way while pressing Enter the second time",
        )
    _write_atomically(config, set_trigger_angles(text, open_deg, closed_deg, str(config)))
    check = load_config(config).rig.trigger
    assert isinstance(check, GelloTriggerConfig)
    console.print(f"Wrote open_deg = {check.open_deg:.2f}, closed_deg = {check.closed_deg:.2f} to {config}",
                  highlight=False)
