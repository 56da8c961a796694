"""``squeezelab export``, ``squeezelab merge`` and ``squeezelab view``.

``export`` writes trials as a LeRobot v3.0 dataset (``--format lerobot``, extra
``[export]``) or as files the original ACT loader reads (``--format act``);
``merge`` makes one squeezelab dataset of several folders with each trial's
provenance; ``view`` replays a recorded trial in rerun (extra ``[view]``).
Bad input is one line on stderr and exit code 2; a failed write (a full disk, a
read-only folder) is one line naming the path and exit code 1, with nothing left under
the output's name.  Every output is locked for the run and published whole at the end
(:mod:`squeezelab.outputs`); an existing one is replaced only with ``--overwrite``.
docs/export.md has the details.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.markup import escape

from squeezelab.cli import app, console, err_console

FORMATS = ("lerobot", "act")


def _fail(msg: str, code: int = 2) -> typer.Exit:
    err_console.print(f"[red]error:[/] {escape(msg)}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


def _left_out(left_out) -> None:
    for path, why in left_out:
        console.print(f"  left out {escape(str(path))}: {escape(why)}", highlight=False, soft_wrap=True)


@app.command("export")
def export_cmd(
    inputs: List[Path] = typer.Argument(..., help="dataset folders or trial files"),
    fmt: str = typer.Option(..., "--format", "-f", help="lerobot | act"),
    out: Path = typer.Option(..., "--out", "-o", help="the new dataset folder (must not exist; see --overwrite)"),
    include_incomplete: bool = typer.Option(
        False, "--include-incomplete", help="export trials with complete = False too"),
    repo_id: str = typer.Option("squeezelab/squeeze", "--repo-id", help="lerobot: the repo id it is loaded under"),
    vcodec: str = typer.Option("auto", "--vcodec", help="lerobot: auto (AV1 if PyAV has it, else h264) | av1 | h264"),
    action: str = typer.Option(
        "move+width", "--action",
        help="lerobot: move+width (relative move and commanded opening, mm; LeRobot's ACT cannot train a 1-d "
             "action) | move"),
    act_length: str = typer.Option("pad", "--act-length", help="act: pad to the longest trial | cut to the shortest"),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="replace OUT if it exists (never an input, never a folder a run is writing)"),
) -> int:
    """Export trials: a LeRobot v3.0 dataset, or files the original ACT loader (tonyzhaozh/act) reads."""
    from squeezelab.export import ExportError

    if fmt not in FORMATS:
        raise _fail(f"--format must be one of {', '.join(FORMATS)}, not {fmt!r}")
    try:
        if fmt == "lerobot":
            from squeezelab.export.lerobot import export_lerobot

            r = export_lerobot(inputs, out, include_incomplete=include_incomplete, repo_id=repo_id,
                               vcodec=vcodec, action=action, overwrite=overwrite)
            names = {"libsvtav1": "AV1 (libsvtav1)", "libx264": "H.264 (libx264)"}
            video = f", video {names.get(r.codec, r.codec)}" if r.codec else ", no camera"
            console.print(f"LeRobot v3.0 dataset {escape(str(out))}: {r.episodes} episode(s), {r.frames} frames "
                          f"at {r.fps} fps{video} ({r.seconds:.1f} s)", highlight=False)
        else:
            from squeezelab.export.act import export_act

            r = export_act(inputs, out, length=act_length, include_incomplete=include_incomplete,
                           overwrite=overwrite)
            console.print(f"ACT dataset {escape(str(out))}: episode_0 … episode_{r.episodes - 1}.hdf5, "
                          f"{r.length} steps each ({r.mode}: {r.padded_steps} padded, {r.dropped_steps} dropped; "
                          f"/observations/is_pad marks padded steps) ({r.seconds:.1f} s)", highlight=False)
    except ExportError as e:
        raise _fail(str(e)) from None
    _left_out(r.left_out)
    return 0


@app.command("merge")
def merge_cmd(
    inputs: List[Path] = typer.Argument(..., help="dataset folders (or trial files) to merge, in this order"),
    out: Path = typer.Option(..., "--out", "-o", help="the merged dataset folder (must not exist; see --overwrite)"),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="replace OUT if it exists (never an input, never a folder a run is writing)"),
    drop_duplicates: bool = typer.Option(
        False, "--drop-duplicates",
        help="keep the first of trials with the same content (step data and draws) and drop the copies, "
             "instead of refusing the merge"),
) -> int:
    """Merge datasets from several folders or rigs into one, renumbered, each trial keeping its provenance."""
    from squeezelab.export import ExportError
    from squeezelab.export.merge import merge

    try:
        r = merge(inputs, out, overwrite=overwrite, drop_duplicates=drop_duplicates)
    except ExportError as e:
        raise _fail(str(e)) from None
    console.print(f"merged {r.trials} trial(s) into {escape(str(out))} ({r.seconds:.1f} s):", highlight=False)
    for s in r.sources:
        console.print(f"  {escape(s['folder'])} (rig {escape(str(s['rig']))}): {s['trials']} trial(s) from "
                      f"episode_{s['first']:04d}", highlight=False)
    for dup, first in r.dropped:
        console.print(f"  dropped {escape(str(dup))}: the same trial as {escape(str(first))}", highlight=False,
                      soft_wrap=True)
    for note in r.notes:
        console.print(f"  note: {escape(note)}", highlight=False, soft_wrap=True)
    _left_out(r.left_out)
    return 0


@app.command("view")
def view_cmd(
    trial: Path = typer.Argument(..., help="a trial file (episode_NNNN.hdf5)"),
    save: Optional[Path] = typer.Option(None, "--save", help="write an .rrd file instead of opening a viewer"),
    connect: Optional[str] = typer.Option(None, "--connect", help="send to a rerun viewer at this gRPC URL"),
    jpeg: Optional[int] = typer.Option(None, "--jpeg", min=1, max=100, help="compress the images (JPEG quality)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="--save: replace the file if it exists"),
) -> int:
    """Replay a recorded trial in rerun: pressure and setpoint, opening, trigger, scale, tactile, wrist image."""
    from squeezelab.liveview import ViewError, replay

    if save is not None and connect is not None:
        raise _fail("give --save or --connect, not both")
    if overwrite and save is None:
        raise _fail("--overwrite is for --save")
    target = f"rrd:{save}" if save is not None else f"connect:{connect}" if connect else "rerun"
    try:
        r = replay(trial, target, jpeg_quality=jpeg, overwrite=overwrite)
    except ViewError as e:
        raise _fail(str(e)) from None
    where = escape(str(save)) if save is not None else (escape(connect) if connect else "the rerun viewer")
    console.print(f"{escape(trial.name)}: {r['steps']} steps, {r['frames']} frames, {r['scale_readings']} scale "
                  f"readings -> {where}", highlight=False)
    return 0


def open_view_option(view: Optional[str]):
    """The live-view observer for ``--view`` (collect, eval), or None; a bad value is a usage
    error.  ``rrd:PATH`` that exists, or is being written by another run, is refused in one
    line (exit 2, :class:`squeezelab.outputs.OutputRefused` / ``OutputBusy``, handled by
    ``main``): these commands have no ``--overwrite``."""
    if not view:
        return None
    from squeezelab.liveview import ViewError, open_view

    try:
        return open_view(view)
    except ViewError as e:
        raise typer.BadParameter(str(e), param_hint="--view") from None
