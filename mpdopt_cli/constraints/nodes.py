"""Hard constraints at the nodes: values, exact Jacobians and the node-terms hook.

For each phase, one generated numpy function (the project's own code
generator, :mod:`mpdopt_cli.symbolic.codegen`, from sympy trees of the
whitelisted parser) evaluates every constraint of the phase and its exact
derivatives with respect to the node state, the node input and t,
vectorised over the nodes and complex-safe (so the complex step goes
through, and so does :meth:`Layout.hessp`).

The input at node k < N_i is U_{i,k}; at the last node it is the phase's
last input U_{i,N_i-1} (with smoothing the controls are states and the
inputs, the rates, appear in no constraint).  The hook
(:func:`make_hook`) adds the Powell-Hestenes-Rockafellar terms of every
constraint at every node to J, with their derivatives seeded into the
discrete adjoint (``Layout.node_terms``), so every method minimises the
augmented J with its exact gradient.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from ..backends.base import NodeTerms
from ..symbolic.codegen import NUMPY_PRELUDE, Output, compile_source, generate
from ..symbolic.model import SymbolicModel
from .spec import Constraint


class NodeConstraints:
    """The constraints of a model, evaluated at the nodes of every phase.

    Parameters
    ----------
    constraints : list of Constraint
    model : SymbolicModel
    steps : list of int
        N_i of every phase.
    """

    def __init__(self, constraints: list[Constraint], model: SymbolicModel,
                 steps: list[int]) -> None:
        self.constraints = constraints
        self.model = model
        self.steps = list(steps)
        self.by_phase: dict[int, list[int]] = {}
        for c_index, c in enumerate(constraints):
            self.by_phase.setdefault(c.phase, []).append(c_index)
        inputs = set(model.u)
        #: Whether a decision can move g at the first phase's node 0: through
        #: the node's input (x0 and t = t0 are fixed).
        self.moves_at_start = [bool(c.expr.free_symbols & inputs) for c in constraints]
        self._functions = {}
        for i, members in self.by_phase.items():
            g = sp.Matrix([constraints[c].expr for c in members])
            outputs = [Output("G", g),
                       Output("Gx", g.jacobian(sp.Matrix(model.x)), matrix=True),
                       Output("Gu", g.jacobian(sp.Matrix(model.u)) if model.u
                              else sp.zeros(len(members), 0), matrix=True),
                       Output("Gt", g.diff(model.t))]
            name = f"constraints_{i}"
            source = generate(name, outputs, model.x, model.u, model.p, model.t, "numpy")
            self._functions[i] = compile_source(source, NUMPY_PRELUDE,
                                                f"constraints of phase {i + 1}")[name]

    def _second(self, i: int):
        """Phase i's generated second derivatives (built on first use: only ddp asks).

        Over (x, node input, t): with optimised durations the node times move.
        """
        cache = self.__dict__.setdefault("_second_functions", {})
        if i not in cache:
            model, members = self.model, self.by_phase[i]
            v = sp.Matrix(list(model.x) + list(model.u) + [model.t])
            outputs = [Output(f"Gvv{j}", sp.hessian(self.constraints[c].expr, v), matrix=True)
                       for j, c in enumerate(members)]
            name = f"constraint_hessians_{i}"
            source = generate(name, outputs, model.x, model.u, model.p, model.t, "numpy")
            cache[i] = compile_source(source, NUMPY_PRELUDE,
                                      f"constraint Hessians of phase {i + 1}")[name]
        return cache[i]

    def phase_hessians(self, i: int, X: np.ndarray, U: np.ndarray, t: np.ndarray,
                       p: np.ndarray, time: bool = False) -> list[np.ndarray]:
        """∇²g of phase i's constraints at its nodes, over v = (x, node input).

        One array (N+1, n+m, n+m) per constraint of the phase (in
        :attr:`by_phase` order); the node input as in :meth:`phase_values`.
        With ``time``, over v = (x, node input, t): (N+1, n+m+1, n+m+1).
        """
        N1 = X.shape[0]
        out = self._second(i)(X, self.node_inputs(U), p, np.asarray(t))
        if not isinstance(out, tuple):
            out = (out,)
        nv = X.shape[1] + U.shape[1] + 1
        keep = nv if time else nv - 1
        # a constant Hessian comes back without the node axis
        return [np.broadcast_to(np.asarray(H), (N1, nv, nv))[:, :keep, :keep] for H in out]

    def on_steps(self, steps: list[int]) -> "NodeConstraints":
        """The same constraints (and generated functions) on other step counts."""
        copy = object.__new__(NodeConstraints)
        copy.__dict__.update(self.__dict__)
        copy.steps = list(steps)
        return copy

    def __len__(self) -> int:
        return len(self.constraints)

    def nodes(self, c_index: int) -> np.ndarray:
        """The node indices of constraint ``c_index`` within its phase."""
        c = self.constraints[c_index]
        N = self.steps[c.phase]
        return np.array([N]) if c.last_only else np.arange(c.first_node, N + 1)

    def counted(self, c_index: int) -> np.ndarray:
        """Which of :meth:`nodes` a decision can move (bool per node).

        Only the first phase's node 0 of a constraint that does not depend on
        the input is fixed: it is checked once, as bad input, before solving.
        """
        mask = np.ones(len(self.nodes(c_index)), bool)
        c = self.constraints[c_index]
        if (c.phase == 0 and not c.last_only and c.first_node == 0
                and not self.moves_at_start[c_index]):
            mask[0] = False
        return mask

    @staticmethod
    def node_inputs(U: np.ndarray) -> np.ndarray:
        """The input at every node: U_k at k < N, the last one repeated at N."""
        return np.concatenate([U, U[-1:]], axis=0)

    def phase_values(self, i: int, X: np.ndarray, U: np.ndarray, t: np.ndarray,
                     p: np.ndarray):
        """(G, Gx, Gu, Gt) of phase i's constraints at its nodes.

        Shapes (N+1, c), (N+1, c, n), (N+1, c, m), (N+1, c) for the c
        constraints of the phase (in :attr:`by_phase` order).
        """
        Un = self.node_inputs(U)
        t = np.asarray(t)
        return self._functions[i](X, Un, p, t)

    def values(self, states, controls, times, p) -> list[np.ndarray]:
        """g of every constraint at its nodes (a list in constraint order)."""
        out: list[np.ndarray] = [np.zeros(0)] * len(self.constraints)
        for i, members in self.by_phase.items():
            G = self.phase_values(i, states[i], controls[i], times[i], p)[0]
            for local, c_index in enumerate(members):
                out[c_index] = G[self.nodes(c_index), local]
        return out

    def start_violations(self, x0: np.ndarray, p: np.ndarray, t0: float = 0.0):
        """Constraints that no decision can change, violated at the first node.

        Returns
        -------
        list of (Constraint, g)
            Each with its value at the first phase's node 0 (state x0, time
            t0, the inputs at 0, which it does not depend on).
        """
        fixed = [c for c in self.by_phase.get(0, [])
                 if not self.constraints[c].last_only and self.constraints[c].first_node == 0
                 and not self.moves_at_start[c]]
        if not fixed:
            return []
        m = len(self.model.u)
        X = np.asarray(x0, float)[None, :]
        G = self._functions[0](X, np.zeros((1, m)), p, np.array([t0]))[0][0]
        members = self.by_phase[0]
        return [(self.constraints[c], float(G[members.index(c)])) for c in fixed]


@dataclass
class Multipliers:
    """The augmented Lagrangian's state: multipliers, penalties and scales.

    Everything is in SCALED units: constraint c is g_c / scale[c], its
    multipliers are in J per unit of the scaled g, its penalty in J per unit
    of the scaled g squared.

    Attributes
    ----------
    scale : ndarray, shape (C,)
    penalty : ndarray, shape (C,)
    start : ndarray, shape (C,)
        The starting penalties (the cap is a multiple of them).
    lam : list of ndarray
        Per constraint, one multiplier per node of :meth:`NodeConstraints.nodes`.
    names : list of str
        The constraints' names (a warm start reuses the state only when they
        and the node counts are the same).
    """

    scale: np.ndarray
    penalty: np.ndarray
    start: np.ndarray
    lam: list[np.ndarray]
    names: list[str] = field(default_factory=list)

    def multipliers(self) -> list[np.ndarray]:
        """Multipliers in J per unit of g (the sensitivities of J to the bounds)."""
        return [lam / s for lam, s in zip(self.lam, self.scale)]

    def copy(self) -> "Multipliers":
        return Multipliers(self.scale.copy(), self.penalty.copy(), self.start.copy(),
                           [lam.copy() for lam in self.lam], list(self.names))


def excess(z, lower: float, upper: float):
    """z - Π_[lower, upper](z), complex-safe (the branch is taken on the real part)."""
    zr = np.real(z)
    zero = np.zeros_like(z)
    return np.where(zr > upper, z - upper, np.where(zr < lower, z - lower, zero))


def phr(g, lam: np.ndarray, rho: float, scale: float, lower: float, upper: float):
    """Powell-Hestenes-Rockafellar term of ``lower <= g <= upper`` and its derivative.

    With y = g / scale and the scaled bounds l, u,

        ψ = ρ/2 · dist(y + λ/ρ, [l, u])² − λ²/(2ρ),

    which is λc + ½ρc² for an equality c = y − l = 0 and
    (max(0, λ + ρc)² − λ²)/(2ρ) for a one-sided c = y − u <= 0 (or l − y).

    Returns
    -------
    psi : ndarray
        ψ at every node.
    dpsi : ndarray
        dψ/dg (per unit of the unscaled g).
    update : ndarray
        ρ · (y + λ/ρ − Π(y + λ/ρ)): the first-order multiplier update.
    """
    y = g / scale
    d = excess(y + lam / rho, lower / scale, upper / scale)
    psi = 0.5 * rho * d * d - lam * lam / (2.0 * rho)
    update = rho * d
    return psi, update / scale, update


def make_hook(nodes: NodeConstraints, state: Multipliers) -> "AugmentedTerms":
    """The ``Layout.node_terms`` hook: Σ over constraints and nodes of ψ.

    ``state`` is read at every call (the outer loop changes it in place).
    """
    return AugmentedTerms(nodes, state)


class AugmentedTerms:
    """Σ over constraints and nodes of ψ (:func:`phr`) as a node-terms hook.

    Called as a :data:`~mpdopt_cli.backends.base.NodeHook` (the cost and its
    first derivatives); :meth:`hessian` gives the second derivatives at every
    node, which the stagewise Newton method adds to its stage Hessians.
    ``state`` is read at every call (the outer loop changes it in place).
    """

    def __init__(self, nodes: NodeConstraints, state: Multipliers) -> None:
        self.nodes = nodes
        self.state = state
        self.m = len(nodes.model.u)
        self.n = len(nodes.model.x)
        cons = nodes.constraints
        self._counted = [nodes.counted(c) for c in range(len(cons))]
        self._node_sets = [nodes.nodes(c) for c in range(len(cons))]

    def _members(self, i):
        """(local index, constraint index, its counted node indices, their multipliers)."""
        for local, c_index in enumerate(self.nodes.by_phase[i]):
            k = self._node_sets[c_index][self._counted[c_index]]
            if len(k):
                yield local, c_index, k, self.state.lam[c_index][self._counted[c_index]]

    def __call__(self, states, controls, times, p) -> NodeTerms:
        nodes, state, m, n = self.nodes, self.state, self.m, self.n
        cons = nodes.constraints
        dtype = np.result_type(*states, *controls, *times, p, 1.0)
        dx = [np.zeros((N + 1, n), dtype) for N in nodes.steps]
        du = [np.zeros((N, m), dtype) for N in nodes.steps]
        dt = [np.zeros(N + 1, dtype) for N in nodes.steps]
        cost = 0.0
        for i in nodes.by_phase:
            G, Gx, Gu, Gt = nodes.phase_values(i, states[i], controls[i], times[i], p)
            N = nodes.steps[i]
            for local, c_index, k, lam in self._members(i):
                c = cons[c_index]
                psi, dpsi, _ = phr(G[k, local], lam, state.penalty[c_index],
                                   state.scale[c_index], c.lower, c.upper)
                cost = cost + psi.sum()
                dx[i][k] += dpsi[:, None] * Gx[k, local, :]
                dt[i][k] += dpsi * Gt[k, local]
                if m:
                    seed = dpsi[:, None] * Gu[k, local, :]
                    # the last node uses the last step's input
                    np.add.at(du[i], np.minimum(k, N - 1), seed)
        return NodeTerms(cost=cost, dx=dx, du=du, dt=dt)

    def hessian(self, states, controls, times, p, time: bool = False) -> list[np.ndarray]:
        """∇²ψ summed over the constraints, at every node, over v = (x_k, node input).

        With c the scaled constraint, ∇²ψ = ρ c_v c_vᵀ where the node is
        active (every node of an equality; of an inequality, where
        λ + ρc > 0) plus ψ'(g) ∇²g: the exact Hessian of the augmented term
        (the second term with the first-order multiplier estimate ψ'(g)).

        With ``time``, over v = (x_k, node input, t_k): the node time is a
        variable too (it moves with optimised durations).

        Returns
        -------
        list of ndarray
            Per phase, shape (N_i + 1, n + m, n + m): at node k < N_i over
            (x_k, U_k), at the last node over (x_N, U_{N-1}); with ``time``
            (N_i + 1, n + m + 1, n + m + 1).
        """
        nodes, state, n, m = self.nodes, self.state, self.n, self.m
        cons = nodes.constraints
        nv = n + m + int(bool(time))
        out = [np.zeros((N + 1, nv, nv)) for N in nodes.steps]
        for i in nodes.by_phase:
            G, Gx, Gu, Gt = nodes.phase_values(i, states[i], controls[i], times[i], p)
            Hg = nodes.phase_hessians(i, states[i], controls[i], times[i], p, time=time)
            for local, c_index, k, lam in self._members(i):
                c = cons[c_index]
                rho, s = state.penalty[c_index], state.scale[c_index]
                _, dpsi, _ = phr(G[k, local], lam, rho, s, c.lower, c.upper)
                z = np.real(G[k, local]) / s + lam / rho
                active = (z > c.upper / s) | (z < c.lower / s) | (c.lower == c.upper)
                parts = [Gx[k, local, :], Gu[k, local, :]]
                if time:
                    parts.append(np.broadcast_to(Gt[k, local], k.shape)[:, None])
                gv = np.concatenate(parts, axis=1)
                out[i][k] += (np.where(active, rho / (s * s), 0.0)[:, None, None]
                              * gv[:, :, None] * gv[:, None, :]
                              + np.real(dpsi)[:, None, None] * Hg[local][k])
        return out
