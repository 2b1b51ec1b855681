"""A finite start for the default method where the guess's rollout is not finite.

Every method of the package is single shooting: J and its gradient come
from one forward RK4 sweep from x0 and its adjoint, so a solve cannot begin
where that sweep overflows (section 2 of docs/format.md: the initial guess is
u = 0 and the file's durations).  Two ways a rollout at u = 0 overflows on a
well-posed problem:

* a phase's motion leaves RK4's stability region at the step h = T_i/N_i
  (a stiff mode, e.g. the back-EMF damping of a light motor,
  λh below -2.79), or grows for long enough to overflow; both shrink with
  the phase's duration;
* the motion reaches a region where the model is singular.

:func:`finite_start` replaces such a start by the first of two rules that
gives one; neither needs knowledge of the model, both are deterministic,
and the first costs eight sweeps, the second a few solves of problems
shorter than the one asked (it runs only where the first cannot):

**The failing phase shortened.**  Where the duration of the phase in which
the rollout first fails is optimised, it is moved towards its lower bound,
T_i(s) = T_i,lo + (1 - s) (T_i - T_i,lo) for s = 1/8, 2/8, ..., 1, and the s of
the least J is kept (eight sweeps).  Not the first s whose J is finite: a
rollout that only just stays finite is no start either (measured on a
runaway x' = x² + u: J = 4e89 there, where ddp finds no positive definite
Newton model and L-BFGS stops at once, its stop test relative to a start
gradient of 8e92).  Under a fixed ``horizon`` the time taken from that
phase goes to the other optimised phases, in proportion to the room below
their upper bounds, so that the start is a point of the horizon.  A
shorter phase is both a shorter step (RK4's stability region reached at a
larger |λ|) and fewer seconds of a growing motion; the controls stay u = 0.

**The horizon extended from a prefix** (where the first rule does not
apply).  The failing phase cut to its first k steps (the same step h, its
duration and bounds scaled by k/N), k = half the nodes its rollout
survives, is a problem whose start is finite; its solve (the resolved
default method, the file's continuation) is padded with the guess's
controls over the steps cut off.  Where that start is still not finite, the
prefix grows to half-way to the node where the padded rollout now fails,
warm-started from the last solve, until the whole horizon is finite (each
prefix longer than the last; none as long as the phase).  A solved prefix
ends near its point constraint's target, an easier state to go on from than
the motion the guess was in.  The solves run on the same compiled model
(:meth:`~mpdopt_cli.backends.layout.Layout.restart`), without the hard
constraints (this is a start, not an answer).

Measured on the two variants of ``bench/robustness.py`` whose u = 0 rollout
is not finite, the default (``auto``) from the start of these rules:
``rover-upright-liftoff`` 18 (the lifted phase's back-EMF damping at
λh ≈ -3.1 with its 0.02 s step): the lifted phase shortened to 0.875 s,
J = 19.684 converged (the second path, 41 iterations), where Ipopt
(multiple shooting) ends at 225689.029; the prefix rule alone gives no
finite start there (hence the order of the rules).
``rover-upright-smooth`` 15 (no optimised duration): prefixes of 20 then
29 of the lifted phase's 50 steps (202 iterations), a start at J 2.3e9 and
J = 155801.418 at the iteration limit, where Ipopt ends at 4.15e9.

Tried and not kept (measured on the same variants of ``bench/robustness.py``
whose u = 0 rollout is not finite): a rollout with the feedback of a
time-varying LQR about the initial state held still (the file's cost
Hessians, the RK4 step's Jacobians, with and without the gaps of the guess
"every node at x0", i.e. the first iteration of a gap-closing DDP) overflows
as well, earlier than u = 0 on one of them: the arm's motion leaves the
region where the linearisation at x0 holds within a few steps.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: Shares s of the way to the lower bound tried, in order (see the module's text).
SHARES = tuple(j / 8 for j in range(1, 9))


class Start(NamedTuple):
    """A replaced start: the decision vector, how it was found, and by which rule."""

    #: The start, shape (layout.size,), its J finite.
    w: np.ndarray
    #: A sentence for the result's message: where the guess failed, what replaced it.
    note: str
    #: "shortened" (the failing phase's duration) or "prefix" (the horizon extended).
    rule: str
    #: Iterations of the solves the rule ran (0 for "shortened").
    nit: int = 0


def finite_start(prep, w0: np.ndarray) -> Start | None:
    """A finite start in place of ``w0`` where ``w0``'s rollout is not finite.

    Parameters
    ----------
    prep : Prepared
        The prepared problem (its layout at the problem as written).
    w0 : ndarray, shape (layout.size,)
        The initial guess.

    Returns
    -------
    Start or None
        The replacement start (same layout, its J finite), a sentence
        saying how it was found and the rule's name; None where ``w0``'s J
        is finite (nothing to replace) or no rule gives a finite start.
    """
    layout = prep.layout
    with np.errstate(all="ignore"):
        if np.isfinite(layout.cost(w0)):
            return None
        failure = layout.evaluate(w0, gradient=False).failure
    if failure is None:  # the states are finite, J is not: no rule here applies
        return None
    names = [ph.name for ph in prep.compiled.phases]
    phase = names.index(failure["phase"])
    where = (f"the rollout of the initial guess is not finite from t = {failure['time']:.6g} s "
             f"in phase '{failure['phase']}'")
    found = shortened(layout, w0, phase)
    if found is None:
        grown = extended(prep, w0, phase, int(failure["node"]))
        if grown is None:
            return None
        w, prefixes, nit = grown
        with np.errstate(all="ignore"):
            f = layout.cost(w)
        N = int(layout.steps[phase])
        return Start(w, f"{where}; started instead from the solution of that phase cut to its "
                     "first " + " then ".join(str(k) for k in prefixes) + f" of {N} steps "
                     f"({nit} iterations), the steps cut off at the guess's controls "
                     f"(J {f:.6g})", "prefix", nit)
    w, T = found
    with np.errstate(all="ignore"):
        f = layout.cost(w)
    moved = [names[j] for j in layout.optimised_phases if j != phase and T[j] != layout.split(w0)[1][j]]
    note = (f"{where}; started instead with that phase's duration shortened to {T[phase]:.6g} s"
            + (f" (the time moved to {', '.join(repr(n) for n in moved)})" if moved else "")
            + f", of eight durations towards its lower bound the one of least J ({f:.6g})")
    return Start(w, note, "shortened")


def shortened(layout, w0: np.ndarray, phase: int) -> tuple[np.ndarray, np.ndarray] | None:
    """``w0`` with phase ``phase``'s duration moved towards its lower bound: the least J of eight.

    Parameters
    ----------
    layout : Layout
    w0 : ndarray, shape (layout.size,)
    phase : int
        The phase whose duration is shortened (must be optimised).

    Returns
    -------
    (ndarray, ndarray) or None
        The start (the controls of ``w0``) and its durations, shape (P,),
        for the share of :data:`SHARES` of the least J (the first of equal
        ones); None where the phase's duration is not optimised, or no
        share gives a finite J.
    """
    if phase not in layout.optimised_phases:
        return None
    U, T0 = layout.split(w0)
    T0 = np.asarray(T0, float)
    lower, upper = _bounds(layout)
    if not np.isfinite(lower[phase]) or lower[phase] >= T0[phase]:
        return None
    others = [j for j in layout.optimised_phases if j != phase]
    best = None
    for share in SHARES:
        T = T0.copy()
        T[phase] = lower[phase] + (1.0 - share) * (T0[phase] - lower[phase])  # s = 1: the bound
        if layout.horizon is not None:
            T = _give(T, T0[phase] - T[phase], others, upper)
            if T is None:  # no room left for the time taken: no point of the horizon
                continue
        w = layout.join(U, T)
        with np.errstate(all="ignore"):
            f = layout.cost(w)
        if np.isfinite(f) and (best is None or f < best[0]):
            best = (f, w, T)
    return None if best is None else best[1:]


def _bounds(layout) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of every phase's duration (-inf/inf where none), seconds."""
    P = len(layout.steps)
    lower, upper = np.full(P, -np.inf), np.full(P, np.inf)
    for i, b in enumerate(layout.duration_bounds):
        if b is not None:
            lower[i], upper[i] = (-np.inf if b[0] is None else float(b[0]),
                                  np.inf if b[1] is None else float(b[1]))
    return lower, upper


def _give(T: np.ndarray, amount: float, others: list[int], upper: np.ndarray):
    """``T`` with ``amount`` seconds added over phases ``others``, in proportion to
    their room below ``upper`` (equal shares where any room is unbounded); None
    where they have less room than that."""
    if not others:
        return None
    room = np.array([upper[j] - T[j] for j in others], float)
    if np.isinf(room).any():
        weights = np.isinf(room).astype(float)
    elif room.sum() > 0.0 and room.sum() >= amount * (1.0 - 1e-12):  # (all of it: round-off)
        weights = room
    else:
        return None
    T = T.copy()
    T[others] = np.minimum(T[others] + amount * weights / weights.sum(), upper[others])
    return T


def extended(prep, w0: np.ndarray, phase: int,
             node: int) -> tuple[np.ndarray, list[int], int] | None:
    """A finite start from solves of the horizon cut inside phase ``phase``.

    Parameters
    ----------
    prep : Prepared
    w0 : ndarray, shape (layout.size,)
        The guess; its controls fill the steps cut off.
    phase : int
        The phase the guess's rollout fails in.
    node : int
        The first node of that phase (0..N) whose state is not finite.

    Returns
    -------
    (ndarray, list of int, int) or None
        The start on the whole horizon (J finite), the step counts of the
        prefixes solved and their iterations; None where no prefix of
        growing length gives one (a prefix's start or solve not finite, or
        no progress).
    """
    from .api import solve  # (the solve path calls this module)

    layout = prep.layout
    N = int(layout.steps[phase])
    U0, T0 = layout.split(w0)
    k, prefixes, controls, durations, nit = max(node // 2, 1), [], None, None, 0
    while k < N:
        part = _cut(prep, T0, phase, k)
        start = part.layout.join(
            [c[:part.layout.steps[j]] for j, c in enumerate(U0 if controls is None else controls)],
            None if durations is None else _scaled(durations, phase, k / N))
        with np.errstate(all="ignore"):
            if not np.isfinite(part.layout.cost(start)):
                return None
        res = solve(part, method=prep.method, init=None if controls is None else start)
        if res.cause == "interrupted":  # a stop meant for the solve, not for this prefix
            raise KeyboardInterrupt
        prefixes.append(k)
        nit += int(res.nit)
        if not np.isfinite(res.cost):
            return None
        U, T = part.layout.split(res.w)
        controls = [u.copy() for u in U0]
        for j, u in enumerate(U):
            controls[j][:len(u)] = u
        durations = _scaled(T, phase, N / k)
        w = layout.join(controls, durations)
        with np.errstate(all="ignore"):
            if np.isfinite(layout.cost(w)):
                return w, prefixes, nit
            failure = layout.evaluate(w, gradient=False).failure
        # half-way to where the padded rollout now fails (its end where only J overflows)
        name = prep.compiled.phases[phase].name
        reach = N if failure is None or failure["phase"] != name else int(failure["node"])
        if reach <= k + 1:
            return None
        k = max(k + 1, (k + reach) // 2)
    return None


def _cut(prep, T0: np.ndarray, phase: int, k: int):
    """``prep`` with phase ``phase`` cut to its first ``k`` steps (same step h;
    its duration and bounds scaled), no hard constraints."""
    import copy

    layout = prep.layout
    N = int(layout.steps[phase])
    steps = list(layout.steps)
    steps[phase] = k
    bounds = list(layout.duration_bounds)
    if bounds[phase] is not None:
        bounds[phase] = tuple(b * k / N for b in bounds[phase])
    part = copy.copy(prep)
    part.layout = layout.restart(steps=steps, durations=_scaled(T0, phase, k / N),
                                 duration_bounds=bounds)
    part.hard = None
    return part


def _scaled(T: np.ndarray, phase: int, factor: float) -> np.ndarray:
    """Durations ``T`` with phase ``phase``'s multiplied by ``factor``."""
    T = np.array(T, float)
    T[phase] *= factor
    return T
