"""How a run ended: the status enum and the one table of outcomes.

Every optimisation result's ``status``, ``cause`` and ``message`` come from
:data:`OUTCOMES` through :func:`outcome`.  The module imports nothing of the
numeric core, so the results-folder reader, the constraints layer and the
command line can use it without loading numba.
"""

from __future__ import annotations

import enum
import re


class Status(enum.IntEnum):
    """How a run ended: the ``status`` of an ``OptimizeResult`` and of a solve's ``Result``.

    An ``IntEnum``, so ``summary.json`` keeps the numbers scipy's
    ``OptimizeResult.status`` would have.  Why exactly a run stopped is the
    result's ``cause``, a key of :data:`OUTCOMES`;
    the message is written from it and is for people, not for code.
    """

    #: First-order stationary (or no decrease left above round-off).
    CONVERGED = 0
    #: The iteration limit was reached first.
    MAX_ITER = 1
    #: The method could not go on (a failed line search, a stall, a start
    #: that is not finite).
    FAILED = 2
    #: Stopped from outside: a callback or an interrupt.
    STOPPED = 3


#: Why a run stops: key (the result's ``cause``) -> (status, success,
#: message template).
_OK, _LIMIT, _FAILED, _STOPPED = Status.CONVERGED, Status.MAX_ITER, Status.FAILED, Status.STOPPED
OUTCOMES = {
    "gtol": (_OK, True, "converged: projected gradient inf-norm {gnorm} < gtol {gtol}"),
    "gtol_scaled": (_OK, True, "converged: projected gradient inf-norm {gnorm} < gtol {gtol} "
                    "x {scale}, its value at the start (J {f}, at the start {f0})"),
    "tol": (_OK, True, "converged: cost decrease {decrease} < tol {tol}"),
    "stationary": (_OK, True, "converged: the projected gradient is exactly zero"),
    "roundoff": (_OK, True, "converged: no further decrease at machine precision"),
    "roundoff_scaled": (_OK, True, "converged: no further decrease at machine precision (the "
                        "decrease left along the projected gradient, about {best}, is below "
                        "{roundoff} |J| = {limit}; projected gradient inf-norm {gnorm})"),
    "max_iter": (_LIMIT, False, "not converged in {max_iter} iterations; raise "
                 "`solver.max_iter` or loosen `solver.gtol`"),
    "stalled": (_FAILED, False, "no progress in the last {count} iterations at iteration {nit} "
                "(J and the projected gradient inf-norm {gnorm} no longer fall, and the "
                "decrease left is above round-off); check the gradient"),
    "line_search": (_FAILED, False, "line search failed at iteration {nit}, also along steepest "
                    "descent ({reason}; projected gradient inf-norm {gnorm}); check the "
                    "gradient, or loosen `solver.tol`/`solver.gtol`"),
    "nonfinite_x0": (_FAILED, False, "the cost or its gradient is not finite at the initial "
                     "guess; start from a point where the problem is defined"),
    "callback": (_STOPPED, False, "stopped by callback"),
    "interrupted": (_STOPPED, False, "interrupted"),
}


_EXPONENT = re.compile(r"e([+-])0*(\d)")


def _num(v: float) -> str:
    """Short scientific form: ``3.1e-11``, ``1e-10`` (no padded exponent)."""
    return _EXPONENT.sub(r"e\1\2", f"{v:.2g}")


def outcome(key: str, **values) -> tuple[Status, bool, str]:
    """Status, success flag and message of the outcome ``key`` of :data:`OUTCOMES`."""
    status, success, template = OUTCOMES[key]
    text = {k: (_num(v) if isinstance(v, float) else v) for k, v in values.items()}
    return status, success, template.format(**text)
