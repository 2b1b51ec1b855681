"""The ``mpdopt`` command: wiring of the typer commands only.

Each command imports its module when it runs, not here: ``mpdopt --help``,
``schema`` and ``check`` then start without numba, scipy's optimisers or
matplotlib, which only ``solve``, ``batch`` and ``plot`` need.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .choices import BACKEND_NAMES, METHOD_NAMES

#: "auto | ddp | ..." for the help of --method and --backend.
_METHODS = " | ".join(METHOD_NAMES)
_BACKENDS = " | ".join(BACKEND_NAMES)

# Help text is plain text: with rich markup on, a bracketed word such as
# `[output]` or `[solver]` (the file's tables) would be taken for a style tag
# and vanish.
app = typer.Typer(
    name="mpdopt", no_args_is_help=True, add_completion=False, rich_markup_mode=None,
    help="Adjoint-based trajectory optimisation of smooth and switched systems.\n\n"
         "Example: mpdopt solve problems/rover-upright-smooth.toml",
    context_settings={"help_option_names": ["-h", "--help"]})

ProblemFile = Annotated[Path, typer.Argument(help="A problem file (.toml, .yaml, .yml).",
                                             metavar="FILE", show_default=False)]
SetOption = Annotated[Optional[list[str]], typer.Option(
    "--set", metavar="KEY=VALUE", help="Override a value of the file: KEY=VALUE, e.g. parameters.Mp=1.2 or "
                  "phases[0].steps=400 (repeatable).", show_default=False)]


def _command(name: str):
    """The function of command ``name``, its module imported now.

    The import is most of a command's start (numba, matplotlib): a Ctrl-C
    during it is one line and exit 130, as at any other moment (typer itself
    would exit 130 silently).
    """
    from importlib import import_module

    from .launch import interrupted
    try:
        return getattr(import_module(f".commands.{name}", __package__), f"{name}_command")
    except KeyboardInterrupt:
        interrupted()


def _version(value: bool) -> None:
    if value:
        from . import __version__
        print(f"mpdopt {__version__}")
        raise typer.Exit(0)


@app.callback()
def main(version: Annotated[bool, typer.Option("--version", callback=_version,
                                               is_eager=True, help="Print the version.")]
         = False) -> None:
    """mpdopt: switched adjoint optimisation from a problem file."""


@app.command("solve")
def solve(file: ProblemFile, overrides: SetOption = None,
          out: Annotated[Optional[Path], typer.Option("--out", "-o", metavar="DIR",
                         help="Results folder (default: [output] dir or results/<name>).")]
          = None,
          method: Annotated[Optional[str], typer.Option(
              metavar="NAME",
              help=f"{_METHODS} (default: the file's [solver] method).")]
          = None,
          max_iter: Annotated[Optional[int], typer.Option(
              metavar="N", help="Iteration limit.")] = None,
          backend: Annotated[Optional[str], typer.Option(
              metavar="NAME", help=f"{_BACKENDS} (default: the file's, else auto).")]
          = None,
          init: Annotated[Optional[Path], typer.Option(
              metavar="DIR", help="Warm start from a previous results folder.")] = None,
          quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress.")] = False,
          as_json: Annotated[bool, typer.Option("--json",
                             help="Print summary.json to standard output.")] = False) -> None:
    """Solve a problem and write its results folder.

    Example: mpdopt solve problems/cartpole-swingup.toml --out results/cp --set phases[0].steps=200
    """
    _command("solve")(file, out, overrides or [], method, max_iter, backend, init, quiet, as_json)


@app.command("check")
def check(file: ProblemFile, overrides: SetOption = None) -> None:
    """Validate and compile a problem file; print what it declares.

    Example: mpdopt check problems/rover-upright.toml
    """
    _command("check")(file, overrides or [])


@app.command("plot")
def plot(folders: Annotated[list[Path], typer.Argument(help="One or more results folders.",
                                                       metavar="DIR")],
         out: Annotated[Optional[Path], typer.Option("--out", "-o", metavar="DIR",
                        help="Where overlaid figures go (several folders).")] = None) -> None:
    """Redraw the figures of a results folder, or overlay several.

    Example: mpdopt plot results/rover-upright results/rover-upright-smooth
    """
    _command("plot")(folders, out)


@app.command("schema")
def schema() -> None:
    """Print the JSON Schema of the problem file.

    Example: mpdopt schema > problem.schema.json
    """
    _command("schema")()


@app.command("batch")
def batch(paths: Annotated[list[Path], typer.Argument(
              help="Problem files, or folders of them (*.toml, *.yaml, *.yml).",
              metavar="PATH", show_default=False)],
          out: Annotated[Path, typer.Option("--out", "-o", metavar="DIR",
                         help="Where the results folders, batch.csv and batch.json go.")],
          jobs: Annotated[Optional[int], typer.Option(
              "--jobs", "-j", metavar="N",
              help="Local processes (default: the number of CPUs).")] = None,
          junit: Annotated[Optional[Path], typer.Option(
              metavar="FILE", help="Also write a JUnit XML report here.")] = None,
          timeout: Annotated[Optional[float], typer.Option(
              metavar="SECONDS",
              help="Time limit of each run (default: none). A run past it is a failed "
                   "run, 'timed out after N s', and the others go on: it is stopped as "
                   "Ctrl-C would stop it (its best iterate is written) and killed 60 s "
                   "later if it has not stopped. With --backend numpy (threads) a run is "
                   "stopped at its next sweep only, so the time before its first sweep "
                   "(reading and compiling) is not limited. Not with --dask.")] = None,
          sweeps: Annotated[Optional[list[str]], typer.Option(
              "--sweep", metavar="KEY=V1,V2,...", help="Solve one file for each value: KEY=V1,V2,... (repeatable: "
                              "every combination).", show_default=False)] = None,
          overrides: SetOption = None,
          method: Annotated[Optional[str], typer.Option(
              metavar="NAME",
              help=f"{_METHODS} (default: each file's).")] = None,
          max_iter: Annotated[Optional[int], typer.Option(
              metavar="N", help="Iteration limit.")] = None,
          backend: Annotated[Optional[str], typer.Option(
              metavar="NAME", help=f"{_BACKENDS} (default: each file's, else auto). With numpy "
                   "the runs go in threads of one process, those of one model in lock-step "
                   "(one batched sweep for all; --jobs has no effect).")] = None,
          figures: Annotated[bool, typer.Option(
              help="Draw the figures of every results folder.")] = True,
          dask: Annotated[Optional[str], typer.Option(
              metavar="ADDRESS", help="Run on the Dask cluster whose scheduler is at this address.")] = None,
          quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress.")]
          = False) -> None:
    """Solve many problem files, or one over a grid of values, in parallel.

    Example: mpdopt batch problems/ --out results/ci --junit results/ci/junit.xml
    """
    _command("batch")(paths, out, jobs, junit, sweeps or [], overrides or [], method, max_iter,
                  backend, figures, dask, quiet, timeout)


@app.command("mpc")
def mpc(file: ProblemFile, overrides: SetOption = None,
        out: Annotated[Optional[Path], typer.Option("--out", "-o", metavar="DIR",
                       help="Results folder (default: [output] dir or results/<name>).")] = None,
        max_iter: Annotated[Optional[int], typer.Option(
            metavar="N", help="Iterations per sample (default: [mpc] max_iter).")] = None,
        backend: Annotated[Optional[str], typer.Option(
            metavar="NAME", help=f"{_BACKENDS} (default: the file's, else auto).")] = None,
        runs: Annotated[Optional[int], typer.Option(
            metavar="N", help="Repeat the loop with seeds seed..seed+N-1; writes runs.csv "
                              "and runs.png.")] = None,
        dask: Annotated[Optional[str], typer.Option(
            metavar="ADDRESS", help="Run the --runs on the Dask cluster at this address.")] = None,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress.")] = False,
        as_json: Annotated[bool, typer.Option("--json",
                           help="Print summary.json to standard output.")] = False) -> None:
    """Run the problem as a model predictive controller against its simulated [mpc.plant].

    Example: mpdopt mpc problems/cartpole-mpc.toml --runs 4
    """
    _command("mpc")(file, out, overrides or [], max_iter, backend, runs, dask, quiet, as_json)
