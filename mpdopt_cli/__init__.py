"""mpdopt: adjoint-based trajectory optimisation of smooth and switched systems.

The command ``mpdopt`` and this API do the same things::

    from mpdopt_cli import load_problem, solve, write_results
    result = solve(load_problem("problems/rover-upright-smooth.toml"))
    write_results(result, "results/rover")
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("mpdopt")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

from .api import (evaluate_controls, prepare, read_results, solve, solve_many,  # noqa: E402
                  write_results)
from .errors import MpdoptError, ProblemError, SolverError  # noqa: E402
from .result import PhaseResult, Result  # noqa: E402
from .spec import load_problem  # noqa: E402

__all__ = ["__version__", "load_problem", "prepare", "solve", "solve_many", "write_results",
           "read_results", "evaluate_controls", "Result", "PhaseResult",
           "MpdoptError", "ProblemError", "SolverError"]
