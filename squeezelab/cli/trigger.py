"""``squeezelab calibrate-trigger``: measure the Gello trigger's released and squeezed angles.

The operator releases the trigger and presses Enter, then squeezes it fully
and presses Enter; each time the command takes the median of a burst of
Present Position reads.  The two angles are written into the rig config's
``[rig.trigger]`` table as ``open_deg`` and ``closed_deg`` -- only those two
values change; every other line of the file (comments, order, spacing) is
kept as it was.

Replacing the config is this command's normal output, so it has no ``--overwrite``: the file
is locked (:func:`squeezelab.outputs.lock_output`, ``.NAME.lock`` beside it) from the moment
it is read until the new one is in place, so a second calibration is refused (exit 2, naming
the holder); the new text is written to a temporary beside it (same mode), synced, and renamed
over it, so the config is always the old one or the new one, never half of each; and a file
changed by someone else while the operator squeezed is not overwritten (nothing written,
exit 2).  A full disk or a read-only folder is one line naming the file (exit 1).
"""

from __future__ import annotations

import contextlib
import os
import re
import stat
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
    """Replace ``path`` by ``text`` whole: a temporary beside it with the file's own mode (mkstemp
    alone would make the config 0600), fsync, rename, fsync of the folder.  A symlink is followed
    (the file it points at is replaced, the link stays).  An OSError is one line naming ``path``."""
    from squeezelab.outputs import write_error

    real = Path(os.path.realpath(path))
    tmp = None
    try:
        mode = stat.S_IMODE(os.stat(real).st_mode)
        fd, tmp = tempfile.mkstemp(prefix=f".{real.name}.", suffix=".partial", dir=str(real.parent))
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            os.fchmod(f.fileno(), mode)
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, real)
        tmp = None
        dfd = os.open(real.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError as e:
        raise write_error(path, e) from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


@app.command("calibrate-trigger")
def calibrate_trigger(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="the rig config (TOML) to read and update"),
    samples: int = typer.Option(25, "--samples", min=1, max=1000, help="reads averaged (median) per position"),
) -> None:
    """Measure the Gello trigger's released and squeezed angles; write open_deg/closed_deg into the config.

    Replacing the config is this command's output (so there is no --overwrite): it is replaced whole
    (a temporary beside it, same mode, renamed over it) and under its lock (.NAME.lock beside it) from
    the first read to the rename; a second calibrate-trigger on the same file is refused (exit 2), and
    a file edited meanwhile is left as it is (nothing written, exit 2)."""
    from squeezelab.outputs import lock_output

    if config is None:
        raise ConfigError("calibrate-trigger writes into a rig config: give it with --config FILE")
    real = Path(os.path.realpath(config))
    with lock_output(real, what="calibrate-trigger"):
        for left in real.parent.glob(f".{real.name}.*.partial"):      # a killed calibration's temporary
            with contextlib.suppress(OSError):
                left.unlink()
        _calibrate(config, samples)


def _calibrate(config: Path, samples: int) -> None:
    from squeezelab.outputs import OutputRefused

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
    try:
        now = config.read_text(encoding="utf-8")
    except OSError:
        now = None
    if now != text:
        raise OutputRefused(f"{config} changed while the trigger was measured; nothing written (released "
                            f"{open_deg:.2f} deg, squeezed {closed_deg:.2f} deg: run the calibration again)")
    _write_atomically(config, set_trigger_angles(text, open_deg, closed_deg, str(config)))
    check = load_config(config).rig.trigger
    assert isinstance(check, GelloTriggerConfig)
    console.print(f"Wrote open_deg = {check.open_deg:.2f}, closed_deg = {check.closed_deg:.2f} to {config}",
                  highlight=False)
