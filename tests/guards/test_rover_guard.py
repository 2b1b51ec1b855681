"""The normal force of problems/rover-upright-guard.toml against the rover's mechanics.

The example's guard is g = A - b cos(θ) B / c, the numerator of the
follower wheel's normal force N = g / (2 L sin θ) (derived in the file's
header from the paper's eqs. 19-21).  Two checks that do not use that
formula:

* the rigid two-contact model: the paper's eqs. 20-21 with the ground's
  force N at the follower wheel as an unknown and the contact θ'' = 0 as an
  equation, a 3 x 3 linear system solved by numpy, at random states and
  voltages; the free arm's θ'' (eqs. 20-21 without contact) has the sign of
  N, so the arm lifts (θ'' < 0) exactly where N crosses zero;
* a compliant contact: eqs. 20-21 with the arm free and a stiff
  spring-damper ground under the follower wheel, integrated by solve_ivp
  under a voltage ramp; the wheel leaves the ground where the guard,
  evaluated on the rigid roving trajectory (eq. 19), crosses zero.

The guard is the file's own expression (parsed by mpdopt), so a typo in the
file fails here.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from mpdopt_cli.spec.load import load_problem
from mpdopt_cli.symbolic.model import build_model

FILE = Path(__file__).resolve().parents[2] / "problems" / "rover-upright-guard.toml"


@pytest.fixture(scope="module")
def rover():
    """The file's parameters and its guard as a numpy function of (θ, θ', φ, φ', τ)."""
    model = build_model(load_problem(FILE))
    assert model.state_names == ["theta", "dtheta", "phi", "dphi", "tau"]
    values = dict(zip(model.p, model.p_values))
    guard = model.phases[0].guard.subs(values)
    assert guard.free_symbols <= set(model.x)
    g = sp.lambdify(model.x, guard, "numpy")
    return model.parameters, g


def _mass_rhs(P, th, dth, dph, tau):
    """Eqs. 20-21 as M(θ) [θ'', φ''] = [A, B] (the arm free)."""
    a = P["Mp"] * P["L"] ** 2 + P["Jp"]
    b = P["Mp"] * P["rw"] * P["L"] * math.cos(th)
    current = (P["k"] / P["R"]) * (tau + P["k"] * (dth - dph))
    A = P["Mp"] * P["g"] * P["L"] * math.sin(th) - current
    B = P["Mp"] * P["rw"] * P["L"] * dth ** 2 * math.sin(th) + current
    return np.array([[a, b], [b, P["c"]]]), np.array([A, B])


def test_guard_is_the_two_contact_normal_force(rover):
    """N from the rigid contact's linear system equals g / (2 L sin θ); θ''_free has its sign.

    The tip (the follower wheel's axle) is at height rw + 2 L cos θ, so a
    vertical ground force N there does the virtual work
    N δ(2 L cos θ) = -2 L sin θ N δθ: the generalised force -2 L sin θ N on
    θ, none on φ.  With contact, θ'' = 0 (the arm rests, θ' = 0), and
    [M, (2 L sin θ, 0)ᵀ; (1, 0), 0] [θ''; φ''; N] = [A; B; 0].
    """
    P, g = rover
    rng = np.random.default_rng(3)
    signs = []
    for _ in range(200):
        th = rng.uniform(1.2, 2.4)        # the arm between ~70° and ~140°
        dph = rng.uniform(-15, 15)        # rad/s
        tau = rng.uniform(-10, 20)        # V
        phi = rng.uniform(-2, 2)
        M, rhs = _mass_rhs(P, th, 0.0, dph, tau)
        K = np.zeros((3, 3))
        K[:2, :2] = M
        K[0, 2] = 2 * P["L"] * math.sin(th)
        K[2, 0] = 1.0
        ddth, ddph, N = np.linalg.solve(K, np.r_[rhs, 0.0])
        assert abs(ddth) < 1e-12
        # roving's φ'' is eq. 19's
        assert ddph == pytest.approx((-(P["k"] ** 2 / P["R"]) * dph
                                      + (P["k"] / P["R"]) * tau) / P["c"], rel=1e-12)
        gv = g(th, 0.0, phi, dph, tau)
        assert N == pytest.approx(gv / (2 * P["L"] * math.sin(th)), rel=1e-10, abs=1e-12)
        free = np.linalg.solve(M, rhs)[0]          # the arm released: the lifted θ''
        assert np.sign(free) == np.sign(N)
        signs.append(np.sign(N))
    assert min(signs) < 0 < max(signs)             # both sides of the lift-off were tried
    # statics: at rest with no voltage the tip carries half the arm's weight
    th0 = 5 * math.pi / 9
    assert g(th0, 0.0, 0.0, 0.0, 0.0) / (2 * P["L"] * math.sin(th0)) == pytest.approx(
        P["Mp"] * P["g"] / 2, rel=1e-12)


#: Compliant ground under the follower wheel: stiffness (N/m).
K_GROUND = 1e5


def test_compliant_contact_lifts_where_the_guard_crosses_zero(rover):
    """Under τ = 20 t V the wheel leaves a stiff ground at the guard's zero.

    The ground pushes with N_c = max(0, K d + D d') on a penetration
    d = 2 L (cos θ0 - cos θ) (the follower wheel touches at θ0 = 5π/9), D
    critical for the arm's effective inertia a_eff = a - b² cos² θ0 / c on the
    angular stiffness K_θ = K (2 L sin θ0)², ω = sqrt(K_θ / a_eff).  The
    spring-damper force differs from the rigid contact's by the arm's
    inertia times the deflection's acceleration; the deflection follows the
    slowly varying load with the settling time ~1/ω of a critically damped
    oscillator, so the compliant lift-off (N_c reaching 0) lies within a few
    1/ω of the rigid one: 3/ω ≈ 3.5 ms here (ω ≈ 850 rad/s; measured: the
    two agree to the 0.05 ms grid on which N_c is sampled).  Leaving out the
    wheels' coupling term of the normal force (N = A / (2 L sin θ)) moves
    the zero by 28 ms, more than three times the tolerance.
    """
    P, g = rover
    th0 = 5 * math.pi / 9
    a = P["Mp"] * P["L"] ** 2 + P["Jp"]
    b0 = P["Mp"] * P["rw"] * P["L"] * math.cos(th0)
    lever = 2 * P["L"] * math.sin(th0)
    omega = math.sqrt(K_GROUND * lever ** 2 / (a - b0 ** 2 / P["c"]))
    D = 2 * math.sqrt(K_GROUND * (a - b0 ** 2 / P["c"])) / lever
    ramp = 20.0

    def volts(t):
        return ramp * t

    # rigid roving (eq. 19) in closed form: φ'' = (-(k²/R) φ' + (k/R) τ) / c
    alpha, beta = P["k"] ** 2 / (P["R"] * P["c"]), P["k"] * ramp / (P["R"] * P["c"])

    def dphi(t):                       # φ'(0) = 0 under τ = ramp t
        return beta / alpha * (t - (1 - math.exp(-alpha * t)) / alpha)

    def guard(t):
        return g(th0, 0.0, 0.0, dphi(t), volts(t))

    t_star = brentq(guard, 0.0, 3.0, xtol=1e-14)

    def contact(th, dth):
        d = 2 * P["L"] * (math.cos(th0) - math.cos(th))
        dd = 2 * P["L"] * math.sin(th) * dth
        return max(0.0, K_GROUND * d + D * dd) if d > 0 else 0.0

    def rhs(t, y):
        th, dth, _, dph = y
        M, r = _mass_rhs(P, th, dth, dph, volts(t))
        r[0] -= 2 * P["L"] * math.sin(th) * contact(th, dth)
        ddth, ddph = np.linalg.solve(M, r)
        return [dth, ddth, dph, ddph]

    # start in static equilibrium on the spring
    N0 = guard(0.0) / lever
    th_init = math.acos(math.cos(th0) - N0 / K_GROUND / (2 * P["L"]))
    t_grid = np.linspace(0.1, t_star - 0.05, 40)
    sol = solve_ivp(rhs, (0.0, t_star + 0.1), [th_init, 0.0, 0.0, 0.0], method="LSODA",
                    rtol=1e-10, atol=1e-12, dense_output=True, max_step=1e-3)
    assert sol.success
    # before the lift-off the spring carries the rigid contact's force
    for t in t_grid:
        th, dth, _, _ = sol.sol(t)
        assert contact(th, dth) == pytest.approx(guard(t) / lever, rel=2e-2, abs=1e-3)
    # the compliant lift-off: the first time the ground force reaches 0
    ts = np.linspace(t_star - 0.05, t_star + 0.1, 3001)
    forces = np.array([contact(*sol.sol(t)[:2]) for t in ts])
    t_c = ts[np.argmax(forces <= 0.0)]
    assert forces[0] > 0.0 and forces[-1] == 0.0
    print(f"rigid lift-off {t_star:.6f} s, compliant {t_c:.6f} s, 3/omega {3 / omega:.2e} s")
    assert abs(t_c - t_star) <= 3 / omega, (t_c, t_star, 3 / omega)
    # after it the arm rises: θ below θ0
    assert sol.sol(t_star + 0.1)[0] < th0 - 1e-3

    # the check tells the formula from one without the coupling term
    def uncoupled(t):
        return (P["Mp"] * P["g"] * P["L"] * math.sin(th0)
                - (P["k"] / P["R"]) * (volts(t) - P["k"] * dphi(t)))

    t_wrong = brentq(uncoupled, 0.0, 3.0, xtol=1e-14)
    print(f"without the coupling term {t_wrong:.6f} s")
    assert abs(t_wrong - t_star) > 3 * (3 / omega)
