"""Phases with the same expressions share one compiled body in the generated
modules: each kernel is written (and so compiled by numba) once per body, the
repeated phases call it through aliases, with their place on the horizon
(steps, duration, start) as run-time inputs.  References: the numpy backend
(J and gradient), the source text (what is defined), numba's signatures (what
was compiled)."""

import copy
import re

import numpy as np
import pytest

from tests.backends import reference_kernels
from tests.helpers import PENDULUM_PHASE, prepared, random_w
from mpdopt_cli.backends import numba_backend
from mpdopt_cli.ddp import kernels as numba_stagewise
from mpdopt_cli.ddp import method as ddp
from mpdopt_cli.spec import problem_from_dict
from mpdopt_cli.symbolic.compile import compile_model
from mpdopt_cli.symbolic.model import build_model

P = 6


def _data(different: int | None = None) -> dict:
    """P phases alike but for their steps and durations (all optimised);
    phase ``different`` (if any) with other dynamics."""
    phases = []
    for i in range(P):
        ph = copy.deepcopy(PENDULUM_PHASE)
        ph.update(name=f"p{i}", steps=3 + i % 3, duration=0.4 + 0.1 * i,
                  optimize_duration=True, duration_bounds=[0.1, 3.0],
                  point_constraint={"f": ["th - 0.5", "w*u + t"], "Q": [[10.0, 1.0], [1.0, 5.0]]})
        ph["cost"]["terminal"] = "th*w"
        if i == different:
            ph["dynamics"] = {"th": "w", "w": "u - th**3 + sin(t)*w"}
        phases.append(ph)
    return {"name": "alike", "states": ["th", "w"], "controls": ["u"],
            "parameters": {"a": 1.3, "c": "a/10"}, "initial": {"th": 0.4, "w": -0.2},
            "phases": phases}


def _defs(source: str, name: str) -> int:
    """How many functions ``name_<k>`` the source defines."""
    return len(re.findall(rf"^def {name}_\d+\(", source, flags=re.M))


@pytest.mark.parametrize("different, bodies", [(None, [0] * P), (2, [0, 0, 2, 0, 0, 0])])
def test_each_kernel_is_defined_once_per_body(different, bodies):
    compiled = compile_model(build_model(problem_from_dict(_data(different), file="p.toml")))
    assert compiled.bodies == bodies
    own = len(set(bodies))
    sweep = numba_backend.module_source(compiled)
    for name in ("forward_nt", "forward", "backward", "backward_ws", "rhs", "vjp"):
        assert _defs(sweep, name) == own, name
        for i in range(P):
            if bodies[i] != i:
                assert f"\n{name}_{i} = {name}_{bodies[i]}\n" in sweep
    for n_dur in (0, P):
        stage = numba_stagewise.module_source(compiled, "mpdopt_gen_x", n_dur)
        for name in ("stage_real", "_congruence_hess", "_congruence_point_hess",
                     "hess", "point_hess"):
            assert _defs(stage, name) == own, name
        assert "stage_real_5 = stage_real_0" in stage
        compile(stage, "<generated>", "exec")  # valid Python as a whole
        # the complex-step reference is the tests' own module, not the method's
        assert _defs(stage, "stage_data") == 0
        ref = reference_kernels.module_source(compiled, "mpdopt_ddp_x", n_dur)
        assert _defs(ref, "stage_data") == own
        assert "stage_data_5 = stage_data_0" in ref
        compile(ref, "<reference>", "exec")
    compile(sweep, "<generated>", "exec")


def test_shared_kernels_give_the_reference_cost_and_gradient():
    data = _data()
    ref, fast = prepared(data, "numpy"), prepared(data, "numba")
    w = random_w(ref, seed=2)
    U, T = ref.layout.split(w)
    a = ref.backend.evaluate(U, T)
    b = fast.backend.evaluate(U, T)
    assert np.isfinite(a.cost)
    assert b.cost == pytest.approx(a.cost, rel=1e-12)
    for ga, gb in zip(a.grad_u, b.grad_u):
        assert np.max(np.abs(gb - ga)) <= 1e-12 * np.max(np.abs(ga))
    assert np.max(np.abs(b.grad_T - a.grad_T)) <= 1e-12 * np.max(np.abs(a.grad_T))
    J, gU, gT = fast.backend.cost_and_gradient(U, T)
    assert J == pytest.approx(a.cost, rel=1e-12)
    assert np.max(np.abs(gU - np.concatenate(a.grad_u))) <= 1e-12 * np.max(np.abs(gU))
    # one compiled body: each kernel compiled for the one float signature the
    # six phases share (and complex for H·p, not called here).  The kernels
    # are compiled as callees of the fused sweep: with the sweep's machine
    # code loaded from a warm cache they are never compiled on their own, so
    # a count of none is as right as one; two would be a second compile.
    mod = fast.backend.module
    assert all(getattr(mod, f"forward_{i}") is mod.forward_0 for i in range(P))
    assert len(mod.forward_0.signatures) <= 1 and len(mod.forward_nt_0.signatures) <= 1

    # The stagewise kernels, with the durations as states: the phase index is
    # a run-time input, so one compiled stage_real serves the six phases and
    # their different starts and duration rows; their dJ/dU and dJ/dT are the
    # reference's.
    kern = ddp.stagewise_for(fast.layout)
    assert kern.n_dur == P
    X = np.zeros((kern.nodes, 2))
    offs = kern.offs
    for i, s in enumerate(a.states):
        X[offs[i] + i:offs[i + 1] + i + 1] = s
    Uall = np.ascontiguousarray(np.concatenate(U))
    gu = kern.data(Uall, X, np.asarray(T, float), np.ascontiguousarray(fast.compiled.p, float))
    assert np.max(np.abs(gu - np.concatenate(a.grad_u))) <= 1e-12 * np.max(np.abs(gu))
    dT = kern.g_aug[:, 2:].sum(axis=0) + kern.time_weight
    assert np.max(np.abs(dT - a.grad_T)) <= 1e-12 * np.max(np.abs(a.grad_T))
    assert len(kern.module.stage_real_0.signatures) <= 1  # a callee too, as above
    assert all(getattr(kern.module, f"stage_real_{i}") is kern.module.stage_real_0
               for i in range(P))
