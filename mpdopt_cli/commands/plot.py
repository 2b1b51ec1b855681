"""``mpdopt plot DIR [DIR ...]``: redraw one results folder, or overlay several."""

from __future__ import annotations

from pathlib import Path

from ..console import err, error_boundary, plain
from ..report import plot_folders


def plot_command(folders: list[Path], out: Path | None) -> None:
    with error_boundary():
        written = plot_folders(folders, out)
        for path in written:
            err.print(plain(f"wrote {path}"))  # a path is the user's text, not markup
