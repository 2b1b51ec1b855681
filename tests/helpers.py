"""Shared test helpers: small problems built in code, and exact derivatives."""

from __future__ import annotations

import copy

import numpy as np

from mpdopt_cli.api import Prepared
from mpdopt_cli.spec import problem_from_dict

PENDULUM_PHASE = {
    "duration": 0.7,
    "steps": 6,
    "dynamics": {"th": "w", "w": "-a*sin(th) - c*w + u*cos(t)"},
    "cost": {"Qx": [1.0, 0.5], "Qu": 0.3, "running": "0.1*th**2*w**2 + exp(-t)*u**2"},
}


def problem_dict(phases: int = 1, *, descriptor: bool = False, smoothing: bool = False,
                 point_uses_u: bool = True, optimize_duration: bool = False,
                 bounded: bool = False) -> dict:
    """A nonlinear 2-state, 1-control problem with 1-3 phases.

    Every phase differs (time-dependent, nonlinear, point constraints using
    u), so a wrong adjoint jump or stage term shows in the gradient.
    """
    data = {
        "name": "grad-check",
        "states": ["th", "w"],
        "controls": ["u"],
        "parameters": {"a": 1.3, "c": "a/10"},
        "initial": {"th": 0.4, "w": -0.2},
        "phases": [],
    }
    for i in range(phases):
        ph = copy.deepcopy(PENDULUM_PHASE)
        ph["name"] = f"p{i + 1}"
        ph["duration"] = 0.7 + 0.2 * i
        ph["steps"] = 6 + i
        if i == 1:
            ph["dynamics"] = {"th": "w", "w": "u - th**3 + sin(t)*w"}
        if descriptor and i % 2 == 1 or (descriptor and phases == 1):
            dyn = ph.pop("dynamics")
            ph["descriptor"] = {"mass_matrix": [["1", "0.2*cos(th)"], ["0.2*cos(th)", "2 + sin(th)**2"]],
                                "rhs": [dyn["th"], dyn["w"]]}
        f = ["th - 0.5", "w*u + t" if point_uses_u else "w + t"]
        ph["point_constraint"] = {"f": f, "Q": [[10.0, 1.0], [1.0, 5.0]]}
        ph["cost"]["terminal"] = f"{i + 1}*th*w"
        if optimize_duration:
            ph["optimize_duration"] = True
            ph["duration_bounds"] = [0.1, 3.0]
        data["phases"].append(ph)
    if smoothing:
        data["smoothing"] = {"enabled": True, "initial": {"u": 0.3}, "Qv": 0.05}
    if bounded:
        data["bounds"] = {"u": [-2.0, 2.0]}
    return data


def prepared(data: dict, backend: str = "numpy") -> Prepared:
    return Prepared(problem_from_dict(copy.deepcopy(data)), backend)


def complex_step_gradient(prep: Prepared, w: np.ndarray, eps: float = 1e-30) -> np.ndarray:
    """dJ/dw by the complex step, J(w + i ε e_k) = J + i ε ∂J/∂w_k + O(ε²).

    Exact to round-off (no subtraction), so it checks the adjoint to ~1e-15.
    """
    layout = prep.layout
    out = np.empty(w.size)
    for k in range(w.size):
        wc = w.astype(complex)
        wc[k] += 1j * eps
        U, T = layout.split(wc)
        out[k] = np.imag(prep.backend.evaluate(U, T, gradient=False).cost) / eps
    return out


def random_w(prep: Prepared, seed: int = 0, scale: float = 0.5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w = prep.layout.initial() + scale * rng.standard_normal(prep.layout.size)
    n_dur = len(prep.layout.optimised_phases)
    if n_dur:
        w[-n_dur:] = prep.layout.durations0[prep.layout.optimised_phases] * (1 + 0.1 * rng.random(n_dur))
    return w
