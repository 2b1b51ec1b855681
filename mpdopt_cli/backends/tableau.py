"""The Runge-Kutta method of every backend, written once: classical RK4's tableau.

A Butcher tableau (Butcher, *Numerical Methods for Ordinary Differential
Equations*, Wiley 2016, §23) holds a method's coefficients: stage s reads
z_s = x + h Σ_j a_sj k_j, evaluates k_s = f(z_s, u, t + c_s h), and the step
is x⁺ = x + h Σ_s b_s k_s (and q⁺ = q + h Σ_s b_s L_s for the running cost).
The coefficients are kept exact (fractions) so that the consistency checks
hold exactly.

Every backend takes RK4's coefficients from :data:`RK4`: the numpy backend
reads its float forms (:attr:`ButcherTableau.nodes`, ``weights``,
``coupling``, ``denominator``); the tape interpreter freezes them into its
compiled code; the generated kernels' templates receive them as source
fragments (:meth:`ButcherTableau.fragments`, :meth:`ButcherTableau.weighted_sum`),
written as the same literal numbers in the same arithmetic order as the
hand-written RK4 they replace, so that every backend's step is, bit for bit,
x + h/6 (k_1 + 2 k_2 + 2 k_3 + k_4).

The sweeps and their adjoints are written for explicit methods whose stage s
reads the previous stage's slope alone (a_sj = 0 unless j = s - 1), as RK4's
does; :attr:`ButcherTableau.coupling` refuses any other tableau.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from fractions import Fraction

__all__ = ["ButcherTableau", "RK4"]


@dataclass(frozen=True)
class ButcherTableau:
    """The coefficients of an explicit Runge-Kutta method.

    Parameters
    ----------
    a : tuple of tuple of Fraction
        The strictly lower triangle of the Runge-Kutta matrix by rows: row s
        (s = 0 .. stages - 1) holds a_s0 .. a_s(s-1), so row 0 is empty.
    b : tuple of Fraction
        The weights b_s of the step.
    c : tuple of Fraction
        The nodes c_s: stage s is evaluated at t + c_s h.

    Raises
    ------
    ValueError
        When the sizes disagree, a row of ``a`` does not sum to its node
        (the stages would not be consistent in time) or ``b`` does not sum
        to 1 (the method would not be consistent).
    """

    a: tuple[tuple[Fraction, ...], ...]
    b: tuple[Fraction, ...]
    c: tuple[Fraction, ...]

    def __post_init__(self) -> None:
        s = len(self.b)
        if len(self.c) != s or len(self.a) != s:
            raise ValueError(f"a tableau of {s} weights needs {s} nodes and {s} rows of a, "
                             f"not {len(self.c)} and {len(self.a)}")
        for row, (coeffs, node) in enumerate(zip(self.a, self.c)):
            if len(coeffs) != row:
                raise ValueError(f"row {row} of an explicit tableau's a holds {row} entries, "
                                 f"not {len(coeffs)}")
            if sum(coeffs, Fraction(0)) != node:
                raise ValueError(f"row {row} of a sums to {sum(coeffs, Fraction(0))}, "
                                 f"not to its node c = {node}")
        if sum(self.b, Fraction(0)) != 1:
            raise ValueError(f"the weights b sum to {sum(self.b, Fraction(0))}, not 1")

    @property
    def stages(self) -> int:
        """The number of stages s."""
        return len(self.b)

    @property
    def nodes(self) -> tuple[float, ...]:
        """c_s as floats."""
        return tuple(float(v) for v in self.c)

    @property
    def denominator(self) -> float:
        """The least common denominator d of the weights: b_s = w_s / d."""
        return float(math.lcm(*(v.denominator for v in self.b)))

    @property
    def weights(self) -> tuple[float, ...]:
        """The integer weights w_s = d b_s (RK4: 1, 2, 2, 1), as floats.

        The step is written x + h/d Σ w_s k_s: for RK4 the textbook
        h/6 (k_1 + 2 k_2 + 2 k_3 + k_4), whose arithmetic every backend shares.
        """
        d = Fraction(int(self.denominator))
        return tuple(float(v * d) for v in self.b)

    @property
    def coupling(self) -> tuple[float, ...]:
        """a_s(s-1), the coefficient of stage s's input on the previous slope (0.0 for s = 0).

        Raises
        ------
        ValueError
            For a tableau whose stages read other slopes than the previous
            one: the sweeps and adjoints are written for z_s = x + a_s h k_(s-1).
        """
        for row, coeffs in enumerate(self.a):
            if any(coeffs[:-1]):
                raise ValueError(f"stage {row} of this tableau reads more than the previous "
                                 "stage's slope; the kernels carry only that one")
        return (0.0,) + tuple(float(coeffs[-1]) for coeffs in self.a[1:])

    def weighted_sum(self, term: str, breaks: dict[int, str] | None = None) -> str:
        """Source of Σ_s w_s term_s with the weights as literals (1.0 left out).

        Parameters
        ----------
        term : str
            The stage's term with ``{s}`` for its index, e.g. ``"K[k, {s}, j]"``.
        breaks : dict, optional
            Stage index → the text that starts its line (a newline and an
            indentation) where the sum continues on a new line before that
            stage's term.

        Returns
        -------
        str
            For RK4 and ``"k{s}"``: ``"k0 + 2.0 * k1 + 2.0 * k2 + k3"``, added
            left to right as written.
        """
        breaks = breaks or {}
        out = ""
        for s, w in enumerate(self.weights):
            text = term.format(s=s) if w == 1.0 else f"{w!r} * {term.format(s=s)}"
            if s:
                out += f"{breaks[s]}+ " if s in breaks else " + "
            out += text
        return out

    def fragments(self) -> dict[str, str]:
        """Source fragments of the generated kernels' templates, by placeholder name.

        ``STAGES`` and ``LAST`` (the stage count and last index), ``DEN``
        (the weights' denominator d), and, as expressions of the stage index
        ``s``, ``C`` (c_s), ``W`` (w_s) and ``A`` (a_s(s-1), for s > 0): the
        conditional expressions over s the kernels evaluate per stage.
        """
        return {"STAGES": str(self.stages), "LAST": str(self.stages - 1),
                "DEN": repr(self.denominator),
                "C": stage_select(self.nodes),
                "W": stage_select(self.weights),
                "A": stage_select(self.coupling[1:], first=1)}


def stage_select(values, var: str = "s", first: int = 0) -> str:
    """A conditional expression of ``var`` that is ``values[var - first]``.

    The most frequent value (on a tie the one first met later) is the
    final ``else``; the others, in stage order, test the indices that
    hold them: (0.0, 0.5, 0.5, 1.0) gives
    ``0.0 if s == 0 else (1.0 if s == 3 else 0.5)``.
    """
    values = tuple(values)
    order = list(dict.fromkeys(values))
    count = Counter(values)
    default = max(reversed(order), key=lambda v: count[v])
    text = repr(default)
    for v in reversed([v for v in order if v != default]):
        idx = [f"{var} == {first + k}" for k, w in enumerate(values) if w == v]
        cond = idx[0] if len(idx) == 1 else "(" + " or ".join(idx) + ")"
        inner = text if text == repr(default) else f"({text})"
        text = f"{v!r} if {cond} else {inner}"
    return text


#: Classical fourth-order Runge-Kutta (Kutta, 1901).
RK4 = ButcherTableau(
    a=((), (Fraction(1, 2),), (Fraction(0), Fraction(1, 2)),
       (Fraction(0), Fraction(0), Fraction(1))),
    b=(Fraction(1, 6), Fraction(1, 3), Fraction(1, 3), Fraction(1, 6)),
    c=(Fraction(0), Fraction(1, 2), Fraction(1, 2), Fraction(1)),
)
