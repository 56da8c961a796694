"""The ``squeezelab`` command line.

Each command group lives in its own module and registers itself on
:data:`app`.  :func:`main` maps the project's errors to one-line messages and
exit codes: 2 for a bad config or bad usage, 1 for a device or data error,
130 for an abort -- never a traceback for an operator's mistake.
"""

from __future__ import annotations

import logging
import sys

import typer
from rich.console import Console
from rich.markup import escape

app = typer.Typer(
    name="squeezelab",
    help="Collect, learn from and score instrumented squeeze-bottle demonstrations (simulated rig by default).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)
console = Console()
err_console = Console(stderr=True)

config_app = typer.Typer(help="Show and check configs.", no_args_is_help=True)
app.add_typer(config_app, name="config")
sim_app = typer.Typer(help="The simulated rig: calibration against the paper; the fake lab (real drivers, fake devices).",
                      no_args_is_help=True)
app.add_typer(sim_app, name="sim")


def _register() -> None:
    # Importing a command module registers its commands on `app`.
    from squeezelab.cli import collect, config_cmd, sim_cmd  # noqa: F401
    import importlib

    for optional in ("score", "train", "devices", "teleop", "reproduce", "trigger", "export", "fakelab", "tune"):
        try:
            importlib.import_module(f"squeezelab.cli.{optional}")
        except ModuleNotFoundError as e:
            if e.name != f"squeezelab.cli.{optional}":
                raise


def _stop_signals_interrupt() -> None:
    """SIGTERM and SIGHUP (systemd, Docker, a closed terminal) stop a command as Ctrl-C does.

    Outside a collection run (training, scoring) they raise KeyboardInterrupt, which
    every long command handles (training saves ``last.pt``); during a run the
    session's own handlers bring the rig to its safe state first."""
    import signal

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        try:
            signal.signal(sig, interrupt)
        except (ValueError, OSError):      # not the main thread
            pass


def main(argv: list[str] | None = None) -> int:
    from squeezelab.config import ConfigError
    from squeezelab.dataset import DatasetBusy, DatasetWriteError
    from squeezelab.devices import DeviceError
    from squeezelab.episodes import EpisodeError

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    _stop_signals_interrupt()
    _register()
    try:
        app(args=argv, prog_name="squeezelab")
    except SystemExit as e:         # typer/click exit normally through SystemExit
        code = e.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except ConfigError as e:
        err_console.print(f"[red]config error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        return 2
    except DatasetBusy as e:
        err_console.print(f"[red]dataset busy:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        return 2
    except DatasetWriteError as e:
        err_console.print(f"[red]write error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        return 1
    except DeviceError as e:
        err_console.print(f"[red]device error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        if e.hint:
            err_console.print(f"  hint: {escape(e.hint)}", highlight=False, soft_wrap=True)
        return 1
    except EpisodeError as e:
        err_console.print(f"[red]data error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        return 1
    except KeyboardInterrupt:
        err_console.print("interrupted")
        return 130
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
