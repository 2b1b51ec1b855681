"""The names a problem file and the command line may choose from, in one place.

The spec's literals, the command line's checks and their error messages
read these tuples; the registries that implement them
(:data:`mpdopt_cli.optimize.METHODS`, :data:`mpdopt_cli.backends.BACKENDS`,
:data:`mpdopt_cli.optimize.LINE_SEARCHES`) are held to them by a test.  The
module imports only the error types, so validating a file does not load
the numeric core.
"""

from __future__ import annotations

from .errors import ProblemError

#: Optimisation methods: ``"auto"`` (ddp where it applies, else lbfgs), then the
#: keys of the one registry :data:`mpdopt_cli.optimize.METHODS` in its order (the
#: stagewise Newton method and the line-search methods; a test holds them equal).
METHOD_NAMES: tuple[str, ...] = ("auto", "ddp", "lbfgs", "cg", "sd", "newton-cg")

#: Backends of the sweeps: ``"auto"`` (the interpreter for a model whose
#: kernels are not compiled yet, else the compiled kernels; see
#: :func:`mpdopt_cli.backends.tape_backend.auto_backend`), the numpy
#: reference, the compiled kernels, and the interpreter that runs every
#: model with one compiled program.
BACKEND_NAMES: tuple[str, ...] = ("auto", "numpy", "numba", "tape")

#: Line searches of the line-search methods.
LINE_SEARCH_NAMES: tuple[str, ...] = ("wolfe", "armijo", "brent")

#: Stopping rules (``solver.stop``).
STOP_NAMES: tuple[str, ...] = ("stationary", "decrease")

#: The functions an expression may call (their sympy forms:
#: :data:`mpdopt_cli.symbolic.functions.FUNCTIONS`).
FUNCTION_NAMES: tuple[str, ...] = ("sin", "cos", "tan", "asin", "acos", "atan", "atan2",
                                   "sinh", "cosh", "tanh", "exp", "log", "sqrt", "abs")

#: The constants an expression may name.
CONSTANT_NAMES: tuple[str, ...] = ("pi", "E")

#: Names a problem may not declare for a state, control or parameter: the
#: time ``t``, the constants and the functions.
RESERVED_NAMES: frozenset[str] = frozenset(("t", *CONSTANT_NAMES, *FUNCTION_NAMES))


def unknown_choice(value: str, choices: tuple[str, ...]) -> str | None:
    """The error text for ``value`` outside ``choices``, or None when it is one of them."""
    if value in choices:
        return None
    return f"unknown value '{value}'; choose one of: {', '.join(choices)}"


def check_choice(value: str, choices: tuple[str, ...], option: str) -> str:
    """``value`` when it is one of ``choices``; else bad input naming ``option``.

    Raises
    ------
    ProblemError
        ``value`` is not one of ``choices`` (the message lists them).
    """
    text = unknown_choice(value, choices)
    if text is not None:
        raise ProblemError(text, path=option)
    return value
