"""When a run has converged: the stop rule every method's loop applies.

:class:`StopRule` holds the tests (``solver.stop``) at the scale of a run's
start; :func:`one_scale` makes the runs of one solve (the stages of a
penalty continuation) share that scale.
"""

from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar


#: Stop tests of :class:`StopRule` (``solver.stop``).
STOPS = ("stationary", "decrease")


class StopRule:
    """When a run has converged: one place for every method.

    ``stop = "stationary"`` (the default): success means first-order
    stationary at a stated scale, the projected gradient's inf-norm below
    ``gtol x max(1, |pg(x0)|_inf)`` -- absolute while the start's gradient
    is at most 1, relative to it above (so scaling J or the variables does
    not change when the run stops) -- or, where round-off hides the rest,
    the decrease still possible below the round-off of J (see
    :func:`_at_roundoff`).  A small decrease, or a step that raised J, says
    nothing about stationarity and never stops the run.

    ``stop = "decrease"``: the MPDopt paper's test, J_k - J_{k+1} < ``tol``
    (absolute) after a step that lowered J, beside the absolute gradient
    test ``gtol``.

    Within :func:`one_scale` the runs are the stages of one solve and
    share a scale: each run's start lowers it, none raises it, so a stage
    that starts at a large gradient (a raised penalty's) stops where an
    earlier stage would, not at its own, looser, scale.

    Parameters
    ----------
    stop : {"stationary", "decrease"}
    tol, gtol : float
        As :func:`mpdopt_cli.optimize.minimize`.
    f0, gnorm0 : float
        J and the projected gradient's inf-norm at the start of the run.
    """

    def __init__(self, stop: str, tol: float, gtol: float, f0: float, gnorm0: float) -> None:
        if stop not in STOPS:
            raise ValueError(f"unknown stop test {stop!r}; valid: {', '.join(STOPS)}")
        shared = _SCALE.get()
        if shared is not None:
            if shared and shared[1] <= gnorm0:
                f0, gnorm0 = shared
            else:
                shared[:] = [f0, gnorm0]
        self.stop, self.tol, self.gtol, self.f0 = stop, tol, gtol, f0
        self.scale = max(1.0, gnorm0) if stop == "stationary" else 1.0

    def gradient(self, gnorm: float, f: float):
        """(outcome key, values) when the gradient test holds, else None."""
        if gnorm < self.gtol * self.scale:
            if self.scale > 1.0:
                return "gtol_scaled", dict(gnorm=gnorm, gtol=float(self.gtol),
                                           scale=float(self.scale), f=float(f),
                                           f0=float(self.f0))
            return "gtol", dict(gnorm=gnorm, gtol=float(self.gtol))
        if gnorm == 0:  # a gradient of exactly zero stops the run even with gtol = 0
            return "stationary", {}
        return None

    def decrease(self, decrease: float):
        """(outcome key, values) when the MPDopt paper's decrease test holds, else None."""
        # tol = 0 leaves the decision to gtol; a rise in J is not convergence
        if self.stop == "decrease" and self.tol > 0 and 0 <= decrease < self.tol:
            return "tol", dict(decrease=float(decrease), tol=float(self.tol))
        return None


#: [J, projected-gradient inf-norm] of the start that sets the scale of the
#: runs within :func:`one_scale` (empty until the first run; None outside).
_SCALE: ContextVar[list | None] = ContextVar("stop_scale", default=None)


@contextmanager
def one_scale():
    """The runs made within share one stop scale (see :class:`StopRule`).

    For runs that continue one solve, such as the stages of a penalty
    continuation, each starting where the last ended at other weights: the
    scale is the least start gradient met so far, so that a stage is never
    stopped by a looser test than an earlier one, and the continuation's
    path does not loosen where the solve stops.
    """
    token = _SCALE.set([])
    try:
        yield
    finally:
        _SCALE.reset(token)
