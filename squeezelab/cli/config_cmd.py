"""``squeezelab config show``: the effective config, as TOML you can save and edit."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from squeezelab.cli import config_app, console
from squeezelab.config import load_config


@config_app.command("show")
def show(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="rig config (TOML); default: the simulated rig"),
    set_: list[str] = typer.Option([], "--set", help="override one value: section.key=value (repeatable)"),
    as_json: bool = typer.Option(False, "--json", help="JSON instead of TOML"),
) -> None:
    """Print the effective config: defaults, then the file, then --set."""
    cfg = load_config(config, sets=set_)
    if as_json:
        console.print_json(cfg.to_json())
    else:
        console.print(cfg.to_toml(), highlight=False, markup=False, soft_wrap=True)
