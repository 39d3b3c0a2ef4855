"""Placeholder commands of entry points whose issues have not landed yet (they say so, exit 2)."""

from __future__ import annotations

import typer


def add_planned(app: typer.Typer, commands: dict[str, str]) -> None:
    """Register each planned command so `--help` lists it and running it explains its status."""
    for name, what in commands.items():

        def planned(name: str = name, what: str = what) -> None:
            from t2s_data.ui import console

            console.print(f"[yellow]{name}[/]: not built yet ({what}); see the open issues")
            raise typer.Exit(2)

        planned.__doc__ = f"[not built yet] {what}"
        app.command(name=name, context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(planned)
