"""mpdopt: adjoint-based trajectory optimisation of smooth and switched systems.

The command ``mpdopt`` and this API do the same things::

    from mpdopt_cli import load_problem, solve, write_results
    result = solve(load_problem("problems/rover-upright-smooth.toml"))
    write_results(result, "results/rover")

``import mpdopt_cli`` loads no numeric library: each name of the API is
imported on first use.  Reading and checking a problem file
(:func:`load_problem`, the errors) needs neither numba nor matplotlib; the
solvers need numba (a dependency of mpdopt), and asking for one where numba
is not installed raises an ImportError that says so.
"""

from ._version import __version__

_LAZY = {
    **dict.fromkeys(["evaluate_controls", "prepare", "read_results", "solve", "solve_many",
                     "write_results"], ".api"),
    **dict.fromkeys(["MpdoptError", "ProblemError", "SolverError"], ".errors"),
    **dict.fromkeys(["PhaseResult", "Result"], ".result"),
    "load_problem": ".spec",
    **dict.fromkeys(["run_mpc", "write_mpc_results", "MpcResult"], ".mpc"),
}

__all__ = ["__version__", "load_problem", "prepare", "solve", "solve_many", "write_results",
           "read_results", "evaluate_controls", "Result", "PhaseResult",
           "MpdoptError", "ProblemError", "SolverError", "run_mpc", "write_mpc_results",
           "MpcResult"]


def __getattr__(name: str):
    # The API is imported on first use: `import mpdopt_cli` (and the console
    # script's start) loads no numeric library until something needs it.
    if name in _LAZY:
        from importlib import import_module
        try:
            module = import_module(_LAZY[name], __name__)
        except ModuleNotFoundError as exc:
            if exc.name != "numba":
                raise
            raise ImportError(
                f"mpdopt_cli.{name} needs numba, which is not installed: the solvers' "
                "compiled kernels are built with it (pip install numba). Reading and "
                "checking a problem file (load_problem, mpdopt check, mpdopt schema) "
                "works without it.") from exc
        value = getattr(module, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
