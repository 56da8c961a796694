"""The ``squeezelab`` command line.

Each command group lives in its own module and registers itself on
:data:`app`.  :func:`main` maps the project's errors to one-line messages and
exit codes: 2 for a bad config or bad usage, 1 for a device or data error,
130 for an abort -- never a traceback for an operator's mistake, nor for a full or
read-only disk (any ``OSError`` that reaches it is one line naming the path).

The consoles write through :class:`squeezelab.display.ConsoleStream`: a terminal
that closes or a standard output piped into ``head`` never turns a write into a
traceback (a run then stops as on Ctrl-C), and Python's flush at exit never prints
"Exception ignored ... BrokenPipeError".
"""

from __future__ import annotations

import logging
import sys

import typer
from rich.console import Console
from rich.markup import escape

from squeezelab.display import STDERR, STDOUT

app = typer.Typer(
    name="squeezelab",
    help="Collect, learn from and score instrumented squeeze-bottle demonstrations (simulated rig by default).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)
console = Console(file=STDOUT)
err_console = Console(file=STDERR, stderr=True)

config_app = typer.Typer(help="Show and check configs.", no_args_is_help=True)
app.add_typer(config_app, name="config")
sim_app = typer.Typer(help="The simulated rig: calibration against the paper; the fake lab (real drivers, fake devices).",
                      no_args_is_help=True)
app.add_typer(sim_app, name="sim")


def _register() -> None:
    """Import every command module: importing one registers its commands on :data:`app`.

    The list is explicit and complete; each module imports its heavy dependencies (torch,
    matplotlib, an SDK) only inside its commands, so a missing extra is a one-line hint when
    that command runs, never a command that silently disappears."""
    from squeezelab.cli import (  # noqa: F401
        collect, config_cmd, devices, export, fakelab, reproduce, score, sim_cmd, train, trigger, tune,
    )


def _stop_signals_interrupt() -> None:
    """SIGTERM and SIGHUP (systemd, Docker, a closed terminal) stop a command as Ctrl-C does.

    Outside a collection run (training, scoring) they raise KeyboardInterrupt, which
    every long command handles (training saves ``last.pt``); during a run the
    session's own handlers bring the rig to its safe state first."""
    import signal

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        if sig == signal.SIGHUP and signal.getsignal(sig) is signal.SIG_IGN:
            continue                       # started under nohup: a closing terminal is to be ignored
        try:
            signal.signal(sig, interrupt)
        except (ValueError, OSError):      # not the main thread
            pass


def main(argv: list[str] | None = None) -> int:
    from squeezelab.config import ConfigError
    from squeezelab.dataset import DatasetBusy, DatasetWriteError
    from squeezelab.devices import DeviceError
    from squeezelab.episodes import EpisodeError
    from squeezelab.outputs import OutputBusy, OutputRefused, OutputWriteError

    # The project's one-line errors: (class, (label, exit code)), the first match wins (DatasetBusy
    # is an OutputBusy): 2 for what the user can correct in the command, 1 for the data or a device.
    one_line = (
        (ConfigError, ("config error", 2)), (DatasetBusy, ("dataset busy", 2)), (OutputBusy, ("output busy", 2)),
        (OutputRefused, ("error", 2)), (OutputWriteError, ("write error", 1)), (DatasetWriteError, ("write error", 1)),
        (DeviceError, ("device error", 1)), (EpisodeError, ("data error", 1)),
    )
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    _stop_signals_interrupt()
    _register()
    try:
        app(args=argv, prog_name="squeezelab")
    except SystemExit as e:         # typer/click exit normally through SystemExit
        code = e.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except tuple(cls for cls, _ in one_line) as e:
        label, code = next(lc for cls, lc in one_line if isinstance(e, cls))
        err_console.print(f"[red]{label}:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
        hint = getattr(e, "hint", None) if isinstance(e, DeviceError) else None
        if hint:
            err_console.print(f"  hint: {escape(hint)}", highlight=False, soft_wrap=True)
        return code
    except KeyboardInterrupt:
        err_console.print("interrupted")
        return 130
    except BrokenPipeError as e:
        if not _stdout_gone():
            return _os_error(e)
        STDOUT.lost(e)             # a write outside the consoles (typer's own echo): as the consoles do
        return 0
    except OSError as e:
        return _os_error(e)
    except Exception as e:
        label = _project_error(e)
        if label is None:
            raise                  # a bug: its traceback is what a report needs
        err_console.print(f"[red]{label}:[/] {escape(str(e) or type(e).__name__)}", highlight=False, soft_wrap=True)
        return 1
    finally:
        _flush_std_streams()
    return 0


#: The project's errors that a command may let through (each command maps its own first,
#: with its own exit code; this is the net under them): the class's qualified name -> label.
_PROJECT_ERRORS = {
    "squeezelab.episodes.EpisodeWriteError": "write error",
    "squeezelab.tune.TuneRefused": "tune refused",
    "squeezelab.training.act.TrainError": "error",
    "squeezelab.training.data.DatasetError": "data error",
    "squeezelab.plots.PlotsUnavailable": "error",
    "squeezelab.export.ExportError": "export error",
    "squeezelab.reproduce.StudyError": "study error",
    "squeezelab.liveview.ViewError": "view error",
    "squeezelab.agents.act.checkpoint.CheckpointError": "checkpoint error",
    "squeezelab.agents.act.policy.SpecMismatch": "checkpoint error",
    "squeezelab.agents.act.runtime.RuntimeSetupError": "error",
    "squeezelab.agents.act.ov_runtime.OpenVINOError": "error",
    "squeezelab.drivers.magtouch_calibration.CalibrationError": "calibration error",
    "squeezelab.drivers.schunk_egk.BusError": "device error",
    "squeezelab.safety.UnsafeAction": "refused",
}


def _project_error(e: BaseException) -> str | None:
    """The label of a project error (matched by name: nothing heavy is imported to know it)."""
    for k in type(e).__mro__:
        label = _PROJECT_ERRORS.get(f"{k.__module__}.{k.__qualname__}")
        if label is not None:
            return label
    return None


def _os_error(e: OSError) -> int:
    from squeezelab.outputs import describe_oserror

    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
    err_console.print(f"[red]error:[/] {escape(where + ': ' if where else '')}{escape(describe_oserror(e))}",
                      highlight=False, soft_wrap=True)
    return 1


def _stdout_gone() -> bool:
    """Whether standard output is a pipe without a reader or a hung-up terminal (asked without writing)."""
    import select

    if STDOUT.closed:
        return True
    try:
        fd = sys.stdout.fileno()
        p = select.poll()
        p.register(fd, 0)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in p.poll(0))
    except (AttributeError, OSError, ValueError):
        return False


def _flush_std_streams() -> None:
    """Flush what Python buffered for stdout and stderr now, so that a closed one is muted
    here (its descriptor to /dev/null) rather than reported by Python at exit."""
    for name, guard in (("stdout", STDOUT), ("stderr", STDERR)):
        stream = getattr(sys, name, None)
        if stream is None or guard.closed:
            continue
        try:
            stream.flush()
        except (OSError, ValueError) as e:
            guard.lost(e)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
