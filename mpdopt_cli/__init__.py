"""mpdopt: adjoint-based trajectory optimisation of smooth and switched systems.

The command ``mpdopt`` and this API do the same things::

    from mpdopt_cli import load_problem, solve, write_results
    result = solve(load_problem("problems/rover-upright-smooth.toml"))
    write_results(result, "results/rover")
"""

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


def _version() -> str:
    # importlib.metadata costs more to import than the whole of `mpdopt --help`
    # needs otherwise; only --version and the results folder ask for it.
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("mpdopt")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "0.0.0"


def __getattr__(name: str):
    # The API is imported on first use: `import mpdopt_cli` (and the console
    # script's start) loads no numeric library until something needs it.
    if name == "__version__":
        value = globals()["__version__"] = _version()
        return value
    if name in _LAZY:
        from importlib import import_module
        value = getattr(import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
