"""The ``mpdopt`` command: the typer app and the commands registered on it.

Each command is a module of :mod:`mpdopt_cli.commands` that declares its own
options and function; it imports the module that does its work when it runs,
not here: ``mpdopt --help``, ``schema`` and ``check`` then start without
numba, scipy's optimisers or matplotlib, which only ``solve``, ``batch`` and
``plot`` need.
"""

from __future__ import annotations

from typing import Annotated

import typer

from .commands import batch, check, mpc, plot, schema, solve

# Help text is plain text: with rich markup on, a bracketed word such as
# `[output]` or `[solver]` (the file's tables) would be taken for a style tag
# and vanish.
app = typer.Typer(
    name="mpdopt", no_args_is_help=True, add_completion=False, rich_markup_mode=None,
    help="Adjoint-based trajectory optimisation of smooth and switched systems.\n\n"
         "Example: mpdopt solve problems/rover-upright-smooth.toml",
    context_settings={"help_option_names": ["-h", "--help"]})


def _version(value: bool) -> None:
    if value:
        from ._version import __version__
        print(f"mpdopt {__version__}")
        raise typer.Exit(0)


@app.callback()
def main(version: Annotated[bool, typer.Option("--version", callback=_version,
                                               is_eager=True, help="Print the version.")]
         = False) -> None:
    """mpdopt: switched adjoint optimisation from a problem file."""


# In the order of `mpdopt --help`.
app.command("solve")(solve.solve_command)
app.command("check")(check.check_command)
app.command("plot")(plot.plot_command)
app.command("schema")(schema.schema_command)
app.command("batch")(batch.batch_command)
app.command("mpc")(mpc.mpc_command)
