"""Where one ddp iteration goes: ``python bench/ddp_profile.py PROBLEM_NAME``.

Times, at the solution of ``problems/PROBLEM_NAME.toml``, the stagewise
derivative kernel (A, B and ∇²H of every step; and the complex-step
reference kernel it replaced, for scale), the Riccati recursion, one
feedback rollout, and for scale one real and one complex forward + adjoint
sweep (per call, microseconds).
"""

import sys
import time

import numpy as np

from mpdopt_cli.api import prepare, solve
from mpdopt_cli.ddp.method import stagewise_for


def per_call_us(f, n=200):
    f()
    t = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t) / n * 1e6


def main(name: str) -> None:
    prep = prepare(f"problems/{name}.toml", backend="numba")
    lay = prep.layout
    res = solve(prep, method="ddp")
    kern = stagewise_for(lay)
    parts, T = lay.split(res.w)
    U = np.ascontiguousarray(np.concatenate(parts))
    p = lay.p
    X = np.zeros((kern.nodes, lay.model.n))
    Un, Xn = np.empty_like(U), np.empty_like(X)
    lo = np.full(lay.m, -np.inf)
    hi = -lo
    kern.rollout(U.copy(), X, 0.0, T, p, lo, hi, Un, X)
    print(f"{name}: {len(U)} steps, n = {lay.model.n}, m = {lay.m}")
    print(f"stage data                  {per_call_us(lambda: kern.data(Un, X, T, p)):9.1f} us")
    args = (X, Un, p, T, kern.offs, kern.nth, kern.A.copy(), kern.B.copy(), kern.H.copy(),
            kern.gu.copy(), kern.gx.copy())
    cs = per_call_us(lambda: kern.module.stage_data(*args))
    print(f"  (the complex-step reference  {cs:9.1f} us)")
    print(f"riccati                     {per_call_us(lambda: kern.riccati(Un, 0.0, lo, hi)):9.1f} us")
    roll = per_call_us(lambda: kern.rollout(Un, X, 1.0, T, p, lo, hi, U, Xn))
    print(f"rollout (one step length)   {roll:9.1f} us")
    b = lay.backend
    print(f"sweep, real (J, grad)       {per_call_us(lambda: b.evaluate(parts, T, p)):9.1f} us")
    cparts = [u.astype(complex) + 1e-30j for u in parts]
    Tc, pc = T.astype(complex), p.astype(complex)
    print(f"sweep, complex (J, grad)    {per_call_us(lambda: b.evaluate(cparts, Tc, pc)):9.1f} us")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "rover-upright")
