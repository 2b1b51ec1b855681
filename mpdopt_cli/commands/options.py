"""The arguments and options that several commands share, and the choices' help.

Each command module declares its own options; those written the same way
in several commands (the problem file, ``--set``, ``--quiet``, ``--json``)
are declared once here.  This module, like every command module, imports
typer and the names of the choices only, so that building the command line
(``mpdopt --help``) loads no numeric library.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from ..choices import BACKEND_NAMES, METHOD_NAMES

#: "auto | ddp | ..." for the help of ``--method``.
METHODS = " | ".join(METHOD_NAMES)
#: "auto | numpy | ..." for the help of ``--backend``.
BACKENDS = " | ".join(BACKEND_NAMES)

ProblemFile = Annotated[Path, typer.Argument(help="A problem file (.toml, .yaml, .yml).",
                                             metavar="FILE", show_default=False)]
SetOption = Annotated[Optional[list[str]], typer.Option(
    "--set", metavar="KEY=VALUE", show_default=False,
    help="Override a value of the file: KEY=VALUE, e.g. parameters.Mp=1.2 or "
         "phases[0].steps=400 (repeatable).")]
ResultsFolder = Annotated[Optional[Path], typer.Option(
    "--out", "-o", metavar="DIR", help="Results folder (default: [output] dir or results/<name>).")]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress.")]
AsJson = Annotated[bool, typer.Option("--json", help="Print summary.json to standard output.")]
MaxIter = Annotated[Optional[int], typer.Option(metavar="N", help="Iteration limit.")]
