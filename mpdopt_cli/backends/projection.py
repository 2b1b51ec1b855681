"""The duration projection: optimised durations that share a fixed horizon.

Under a fixed horizon the optimised durations are the exact Euclidean
projection of their decision variables z onto

    {Σ T = horizon - Σ fixed durations, lo <= T <= hi},

so every iterate keeps the horizon.  :func:`project_durations` computes it;
:class:`HorizonProjection` holds one horizon's share and bounds, keeps the
last projection (an iteration asks for the same z several times), gives the
set of durations that move with z (:meth:`HorizonProjection.sharing`) and
the consistency term that pulls z back onto the feasible set.
"""

from __future__ import annotations

import numpy as np

from ..errors import ProblemError


def project_durations(z: np.ndarray, total: float, lo: np.ndarray, hi: np.ndarray):
    """Exact projection onto {Σ T = total, lo <= T <= hi}.

    T = clip(z - τ, lo, hi) with the scalar τ chosen so the sum holds (the
    sum is piecewise linear in τ: found exactly between its breakpoints, then
    τ recomputed in closed form on the unclipped set so the sum is exact and
    complex perturbations of z go through analytically).

    Returns
    -------
    T : ndarray
        The projected durations.
    unclipped : ndarray of bool
        The components not clipped by the projection (where dT/dz = I - 11ᵀ/k).
    """
    if z.size <= _FEW and not np.iscomplexobj(z):
        return _project_few(z, total, lo, hi)
    zr = np.real(z)
    # Σ clip(z - τ, lo, hi) is piecewise linear and non-increasing in τ with
    # breakpoints z - hi and z - lo: evaluate it at all of them, then
    # interpolate exactly inside the bracketing segment.
    knots = np.unique(np.concatenate([zr - hi, zr - lo]))
    sums = np.clip(zr[None, :] - knots[:, None], lo, hi).sum(axis=1)
    j = int(np.searchsorted(-sums, -total, side="left"))  # first knot with sum <= total
    tau = _bracketed_tau(knots, sums, j, total)
    shifted = zr - tau
    T_real = np.clip(shifted, lo, hi)
    # A duration that only touches its bound still moves with z (one-sided
    # derivative): the optimiser's own box decides whether it may leave it.
    slack = 1e-12 * max(1.0, total)  # τ is only good to round-off
    unclipped = (shifted >= lo - slack) & (shifted <= hi + slack)
    T = T_real.astype(np.result_type(z, float))
    if unclipped.any():
        clamped = T_real[~unclipped].sum()
        tau = (z[unclipped].sum() - (total - clamped)) / unclipped.sum()
        T[unclipped] = z[unclipped] - tau
    return T, unclipped


def _bracketed_tau(knots, sums, j: int, total: float) -> float:
    """τ where the piecewise-linear Σ clip(z - τ, lo, hi) meets ``total``.

    ``sums`` are its values at the sorted ``knots`` (arrays or lists), ``j``
    the first knot whose sum is at most ``total``: linear interpolation
    inside the bracketing segment, the end knot outside them.
    """
    if j == 0:
        return knots[0]
    if j >= len(knots):
        return knots[-1]
    s0, s1 = sums[j - 1], sums[j]
    return knots[j - 1] + (knots[j] - knots[j - 1]) * (s0 - total) / (s0 - s1)


#: Up to this many durations the projection runs on Python floats: numpy's
#: per-call overhead on arrays this small cost ~60 µs a projection, which
#: the optimisers ask for several times an iteration.
_FEW = 8


def _project_few(z: np.ndarray, total: float, lo: np.ndarray, hi: np.ndarray):
    """:func:`project_durations` for a few real durations, the same arithmetic
    on Python floats (sums left to right, as numpy's on fewer than 8 terms)."""
    zs, los, his = z.tolist(), lo.tolist(), hi.tolist()
    rows = list(zip(zs, los, his))
    knots = sorted(set([a - b for a, b in zip(zs, his)] + [a - b for a, b in zip(zs, los)]))
    sums = [sum(min(max(a - t, l), h) for a, l, h in rows) for t in knots]
    j = next((i for i, v in enumerate(sums) if v <= total), len(knots))
    tau = _bracketed_tau(knots, sums, j, total)
    slack = 1e-12 * max(1.0, total)
    T, unclipped = [], []
    for a, l, h in rows:
        shifted = a - tau
        T.append(min(max(shifted, l), h))
        unclipped.append(l - slack <= shifted <= h + slack)
    if any(unclipped):
        clamped = sum(t for t, f in zip(T, unclipped) if not f)
        inside = [a for a, f in zip(zs, unclipped) if f]
        tau = (sum(inside) - (total - clamped)) / len(inside)
        T = [a - tau if f else t for a, t, f in zip(zs, T, unclipped)]
    return np.array(T, float), np.array(unclipped, bool)


class HorizonProjection:
    """The optimised durations' share of a fixed horizon, and their projection onto it.

    Parameters
    ----------
    horizon : float
        The fixed horizon, seconds.
    fixed : float
        Sum of the durations that are not optimised, seconds.
    lo, hi : ndarray, shape (nz,)
        Bounds of the optimised durations, in phase order.

    Raises
    ------
    ProblemError
        When the bounds cannot meet the horizon's share (key path ``horizon``).
    """

    #: μ of the consistency term, per second² of duration mismatch.
    CONSISTENCY = 1.0

    def __init__(self, horizon: float, fixed: float, lo: np.ndarray, hi: np.ndarray) -> None:
        #: (share of the horizon, lo, hi): the arguments of :func:`project_durations`.
        self.share = (horizon - fixed, lo, hi)
        self._last: tuple | None = None  # (z's bytes, (T, unclipped)) of the last real z
        if not lo.sum() <= horizon - fixed <= hi.sum():
            raise ProblemError(
                f"the optimised durations cannot sum to the horizon {horizon:g}: "
                f"their bounds allow {lo.sum():g} to {hi.sum():g} s beside "
                f"{fixed:g} s of fixed phases", path="horizon")

    def project(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`project_durations` onto this share (read-only arrays).

        The last real answer is kept: an iteration asks for the same z
        several times (durations, the consistency term, the chain rule).
        """
        if np.iscomplexobj(z):
            return project_durations(z, *self.share)
        key = z.tobytes()
        last = self._last
        if last is not None and last[0] == key:
            return last[1]
        T, unclipped = project_durations(z, *self.share)
        T.setflags(write=False)
        unclipped.setflags(write=False)
        self._last = (key, (T, unclipped))
        return T, unclipped

    def sharing(self, z: np.ndarray, gz: np.ndarray) -> np.ndarray:
        """The durations that move with z under the horizon, given dJ/dT.

        Where a duration only touches its bound, P(z) has a one-sided
        derivative: it moves with z as long as the shift of the others does
        not push it out.  Which side descent sees depends on the gradient: a
        duration stays on its bound when its reduced gradient gz_i - λ
        points out of the box, λ the horizon's multiplier, and then λ is the
        mean over the others only.  (The mean over all durations makes the
        projected gradient point where the projection cancels it, and a
        line search fails at a minimum.)  The moving set is that of the
        steepest descent direction on the tangent cone, d = Π(-gz) over
        {Σ d = 0, d_i >= 0 on a lower bound, d_i <= 0 on an upper one}: d
        is clip(λ - gz, l, u) with λ making the sum 0, the projection of
        :func:`project_durations` with a zero total.

        Parameters
        ----------
        z : ndarray, shape (nz,)
            Duration variables.
        gz : ndarray, shape (nz,)
            dJ/dT of the optimised durations.

        Returns
        -------
        ndarray of bool, shape (nz,)
            Where dT/dz = I - 11ᵀ/k (k their number); 0 elsewhere.
        """
        T, unclipped = self.project(z)
        total, lo, hi = self.share
        slack = 1e-12 * max(1.0, total)
        at_lo = unclipped & (T <= lo + slack)
        at_hi = unclipped & (T >= hi - slack)
        if not (at_lo.any() or at_hi.any()):
            return unclipped
        gr = np.real(np.asarray(gz))  # a complex step keeps the real point's set
        if not np.isfinite(gr).all():
            return unclipped
        # Finite stand-ins for the unbounded sides: |d_i| <= 2 max|gz| at the root.
        big = 4.0 * float(np.max(np.abs(gr[unclipped]))) + 1.0
        lower = np.where(at_lo, 0.0, -big)[unclipped]
        upper = np.where(at_hi, 0.0, big)[unclipped]
        _, inside = project_durations(-gr[unclipped], 0.0, lower, upper)
        held = np.zeros_like(unclipped)
        moving = np.flatnonzero(unclipped)
        # a component clipped to its cone bound 0 is held; one at ±big cannot be
        held[moving] = ~inside & (at_lo | at_hi)[unclipped]
        return unclipped & ~held

    def consistency(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        """½ μ |z - P(z)|² and its gradient over z.

        J(P(z)) is flat in z wherever the projection clamps all durations but
        one; this term, zero on the feasible set (so the optimum is that of
        J), pulls z back onto it so the iteration cannot stall there.
        """
        T, unclipped = self.project(z)
        d = z - T
        # d(z - P(z))/dz = I - J_P, with J_P = I - 11ᵀ/k on the unclipped set, 0 off it.
        grad = self.CONSISTENCY * self.off_manifold(d, unclipped)
        return 0.5 * self.CONSISTENCY * float(np.real(d @ d)), grad

    def consistency_hessp(self, z: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The consistency term's (Gauss-Newton) Hessian at z times q."""
        _, unclipped = self.project(z)
        return self.CONSISTENCY * self.off_manifold(self.off_manifold(q, unclipped), unclipped)

    @staticmethod
    def off_manifold(d: np.ndarray, unclipped: np.ndarray) -> np.ndarray:
        """(I - J_P)ᵀ d: the mean over the unclipped durations, d itself on the clamped."""
        out = d.copy()
        if unclipped.any():
            out[unclipped] = d[unclipped].mean()
        return out
