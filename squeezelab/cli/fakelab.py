"""``squeezelab sim fake-lab``: rehearse the real rig without hardware.

Starts every device's wire-level fake, fed by one simulated world
(:mod:`squeezelab.sim.fakelab`), writes ``OUT/fakelab.toml`` -- a rig config naming the
**real** drivers pointed at those fakes -- and runs one squeezelab command with it, in this
process (the BLE bottle and the RealSense software device can only be reached from inside it)::

    squeezelab sim fake-lab --out runs/lab                                   # = devices
    squeezelab sim fake-lab --out runs/lab -- calibrate-trigger
    squeezelab sim fake-lab --out runs/lab -- collect --agent pi --trials 2 --out runs/lab/pi
    squeezelab sim fake-lab --out runs/lab -- collect --agent teleop --trials 2 --out runs/lab/teleop
    squeezelab sim fake-lab --out runs/lab -- eval --checkpoint runs/ckpt_pi --trials 2 --out runs/lab/eval

The command gets ``--config OUT/fakelab.toml`` unless it names a config itself.  Its exit
code is the command's.

``OUT`` is this command's output (:mod:`squeezelab.outputs`): it is locked for the whole run
(``.OUT.lock`` beside it; a second fake lab on the same ``OUT`` is refused, exit 2, naming the
holder), and its two files are rewritten on every start -- the lab's ports exist only while it
runs -- keeping the trigger angles a ``calibrate-trigger`` measured.  ``--world`` may not be
one of them.  A folder that cannot be written is one line naming it (exit 1).
"""

from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path
from typing import Optional

import typer

from squeezelab.cli import console, sim_app

#: The commands that run on a rig (the others have nothing to do with the lab).
COMMANDS = ("devices", "collect", "eval", "calibrate-trigger", "config")


@sim_app.command("fake-lab", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def fake_lab(
    ctx: typer.Context,
    out: Path = typer.Option(Path("runs/fakelab"), "--out", "-o",
                             help="folder for the lab's rig config (fakelab.toml) and fingertip calibration"),
    world: Optional[Path] = typer.Option(
        None, "--world",
        help="config whose sim section (the world's parameters) the lab uses (default: the simulated rig's)"),
    seed: int = typer.Option(0, "--seed", help="the lab world's random seed"),
) -> None:
    """Start every device's wire-level fake fed by the simulated world; run COMMAND on the real drivers.

    COMMAND (after --): devices (the default), collect ..., eval ..., calibrate-trigger, config show."""
    from squeezelab.cli import main
    from squeezelab.config import load_config
    from squeezelab.devices import DeviceError
    from squeezelab.outputs import OutputRefused, lock_output, make_dir

    args = list(ctx.args)
    if args[:1] == ["--"]:
        args = args[1:]
    if not args:
        args = ["devices"]
    if args[0] not in COMMANDS:
        raise typer.BadParameter(f"{args[0]!r} does not run on a rig (choose from {', '.join(COMMANDS)})",
                                 param_hint="COMMAND")
    cfg = load_config(world)
    try:
        from squeezelab.sim.fakelab.lab import FakeLab
    except ModuleNotFoundError as e:
        raise DeviceError(f"the fake lab needs the Python module {e.name!r} (its fakes speak the drivers' SDKs)",
                          "pip install 'squeezelab[all]'") from None
    lab = FakeLab(out, cfg=cfg, seed=seed)
    if world is not None:
        for written in (lab.config_path, lab.calibration_path):
            if os.path.realpath(written) == os.path.realpath(world):
                raise OutputRefused(f"--world {world} is the file the fake lab rewrites in --out {out}; "
                                    "copy it elsewhere, or give another --out")
    with lock_output(out, what="fake lab"), _written(out):
        make_dir(out)
        try:
            lab.start()
        except ImportError as e:          # an SDK present but missing its system library (libusb, ...)
            raise DeviceError(f"the fake lab cannot load {e.name or 'a module'!r}: {e}",
                              "pip install 'squeezelab[all]', with the system libraries its SDKs need") from None
        try:
            if "--config" not in args and "-c" not in args:
                args += ["--config", str(lab.config_path)]
            console.print(f"fake lab: 7 fakes running, rig config {lab.config_path}; running: squeezelab "
                          f"{' '.join(args)}", highlight=False)
            person = lab.person_at_terminal() if args[0] == "calibrate-trigger" else contextlib.nullcontext()
            with person:
                code = main(args)
            done = lab.summary()
        finally:
            lab.stop()
    console.print("fake lab: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in done.items()), highlight=False)
    raise typer.Exit(code)


#: the errors of a folder that cannot take the lab's files (anything else is the fakes' own)
_WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM)


@contextlib.contextmanager
def _written(out: Path):
    """The lab's own files (its rig config, the fingertip calibration) failing to be written: one
    line naming the file, not a traceback."""
    from squeezelab.outputs import write_error

    try:
        yield
    except OSError as e:
        if e.errno not in _WRITE_ERRNOS:
            raise
        raise write_error(e.filename or out, e) from None
