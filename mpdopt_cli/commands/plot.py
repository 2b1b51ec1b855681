"""``mpdopt plot DIR [DIR ...]``: redraw one results folder, or overlay several."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ..launch import loading


def plot_command(folders: Annotated[list[Path], typer.Argument(
                     help="One or more results folders.", metavar="DIR")],
                 out: Annotated[Optional[Path], typer.Option(
                     "--out", "-o", metavar="DIR",
                     help="Where overlaid figures go (several folders).")] = None) -> None:
    """Redraw the figures of a results folder, or overlay several.

    Example: mpdopt plot results/rover-upright results/rover-upright-smooth
    """
    with loading():  # the reporters load matplotlib
        from ..console import err, error_boundary, plain
        from ..report import plot_folders
    with error_boundary():
        written = plot_folders(folders, out)
        for path in written:
            err.print(plain(f"wrote {path}"))  # a path is the user's text, not markup
