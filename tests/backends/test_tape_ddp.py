"""The ddp method on the tape: the compiled stage kernels' numbers, with no compile per model.

The reference is the specialised code of the same model: the stagewise
module that :mod:`mpdopt_cli.ddp.kernels` generates and numba
compiles, with the Riccati recursion compiled for the model's size.  The
tape's kernels (:mod:`mpdopt_cli.backends.tape_vm`) are generic code that
only shares the arithmetic with it, so bit-for-bit agreement of every
output checks the lowering of each generated function and each loop of the
interpreted kernels.  Both sides compile once for the test cache folder
(the numba side per model; two small models here).
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import prepared, problem_dict
from mpdopt_cli import api
from mpdopt_cli.spec import problem_from_dict

pytest.importorskip("numba")

from mpdopt_cli.backends.tape_backend import TapeStagewise  # noqa: E402  (needs numba)
from mpdopt_cli.ddp import method as ddp  # noqa: E402

#: Two phases, the second a descriptor phase, both durations optimised (the
#: stage kernels carry the durations as states: n_dur = P).
DESCRIPTOR = problem_dict(phases=2, descriptor=True, optimize_duration=True)

#: A reset into the second phase (its R_x, R_t and curvature composed into
#: the first phase's last step), the durations fixed (n_dur = 0).
RESET = {
    "name": "tape-ddp-reset",
    "states": ["y", "vy"], "controls": ["u"],
    "parameters": {"g": 2.0, "e": 0.7},
    "initial": {"y": 1.0, "vy": 0.3},
    "phases": [
        {"name": "fall", "duration": 0.9, "steps": 5,
         "dynamics": {"y": "vy", "vy": "u - g - 0.1*vy*y"},
         "cost": {"Qx": [0.2, 0.1], "Qu": 0.5, "running": "0.1*sin(t)*u*y"}},
        {"name": "rise", "duration": 0.6, "steps": 4,
         "reset": {"vy": "-e*vy + 0.3*sin(t)*y + 0.1*t", "y": "y + 0.2*t*vy**2"},
         "dynamics": {"y": "vy", "vy": "u*cos(t) - g"},
         "cost": {"Qu": 0.3, "terminal": "y**2*vy + 0.5*(y - 1)**2"}},
    ],
    "solver": {"method": "ddp"},
}

MODELS = {"descriptor": DESCRIPTOR, "reset": RESET}


@pytest.fixture(scope="module", params=sorted(MODELS))
def pair(request):
    """(tape, numba) Prepared of one model, each with its stage kernels built."""
    data = MODELS[request.param]
    preps = [api.Prepared(problem_from_dict(copy.deepcopy(data)), b) for b in ("tape", "numba")]
    kernels = [ddp.stagewise_for(p.layout) for p in preps]
    assert isinstance(kernels[0], TapeStagewise) and not isinstance(kernels[1], TapeStagewise)
    return request.param, preps, kernels


def _outputs(kern, prep, seed):
    """Everything the stage kernels give along one nominal, as a list of arrays."""
    model = prep.compiled
    rng = np.random.default_rng(seed)
    U = np.ascontiguousarray(0.2 + 0.4 * rng.standard_normal((int(kern.offs[-1]), model.m)))
    T = np.array([ph.duration for ph in model.phases], float) * (1 + 0.1 * rng.random(len(
        model.phases)))
    p = np.ascontiguousarray(model.p, float)
    lo, hi = np.full(model.m, -1.5), np.full(model.m, 1.5)  # some inputs at a bound
    X = np.zeros((kern.nodes, model.n))
    free = np.full(model.m, np.inf)
    out = [kern.rollout(U.copy(), X, 0.0, T, p, -free, free, U, X), X.copy()]
    node_seed = 0.3 * rng.standard_normal((kern.nodes, model.n))
    for s in (None, node_seed):
        kern.H[:] = 0.0
        out += [kern.data(U, X, T, p, s).copy(), kern.A.copy(), kern.B.copy(), kern.H.copy(),
                kern.g_aug.copy()]
        if kern.Apre is not None:
            out += [kern.Apre.copy(), kern.Bpre.copy()]
    for delta in (1e-8, 30.0):  # the first may fail (not positive definite), the second not
        out.append(np.array(kern.riccati(U, delta, lo, hi), float))
        out += [kern.kff.copy(), kern.Kfb.copy(), kern.S0.copy(), kern.s0.copy()]
    Un, Xn = U.copy(), X.copy()
    dT = 0.01 * rng.standard_normal(len(T))
    out += [kern.rollout(U, X, 0.6, T + dT, p, lo, hi, Un, Xn, dT), Un, Xn, kern.res.copy()]
    return out


def test_stage_data_is_the_compiled_kernels(pair):
    """A, B, ∇²H, dJ/dU, the duration terms (unseeded and with node seeds), the
    gains and the value model, and both rollouts: equal to the last bit."""
    name, preps, kernels = pair
    got, want = (_outputs(k, p, seed=11) for k, p in zip(kernels, preps))
    assert len(got) == len(want)
    assert np.isfinite(want[0]) and want[0] != 0.0
    if name == "reset":
        assert kernels[0].Apre is not None  # the reset path ran
    else:
        assert kernels[0].n_dur == 2  # the durations' rows and columns ran
    for a, b in zip(got, want):
        assert np.array_equal(np.asarray(a), np.asarray(b)), name
    assert np.abs(want[4]).max() > 0  # the Hessians are not trivially zero


def test_ddp_takes_the_same_iterations_on_the_tape(pair):
    """The whole method on either set of kernels: the same iterations and J."""
    name, preps, _ = pair
    results = [api.solve(p, method="ddp", max_iter=30) for p in preps]
    assert results[0].nit == results[1].nit > 1
    assert results[0].cost == results[1].cost
    assert results[0].cost_history == results[1].cost_history
    np.testing.assert_array_equal(results[0].u, results[1].u)


def test_auto_runs_the_tape_until_the_kernels_are_compiled(pair, tmp_path, monkeypatch):
    """backend = "auto": numba once the file's method has its kernels compiled (the
    fixture's numba Prepared compiled them and recorded it), the tape in a cache folder
    that has none and for a method not compiled yet; numba for newton-cg either way; a
    named backend is never replaced; a recorded compile is taken at once."""
    from mpdopt_cli.backends.tape_backend import auto_backend, kernels_ready, mark_ready

    name, preps, _ = pair
    model = preps[1].compiled
    problem = preps[1].problem
    method = problem.solver.method
    assert problem.solver.backend == "auto"
    assert kernels_ready(model, method)
    assert auto_backend(model, method) == "numba"
    assert api.Prepared(problem).backend.name == "numba"
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path))  # nothing compiled in there
    for m in ("auto", "ddp", "lbfgs", "cg", "sd"):
        assert auto_backend(model, m) == "tape"
    assert auto_backend(model, "newton-cg") == "numba"
    assert api.Prepared(problem).backend.name == "tape"
    assert api.Prepared(problem, "numpy").backend.name == "numpy"  # named: kept
    mark_ready(model, "lbfgs")  # what a numba solve by lbfgs (or its background compile) leaves
    assert auto_backend(model, "lbfgs") == "numba"
    assert auto_backend(model, "ddp") == "tape"  # ddp's kernels are others


def test_a_closed_loop_compiles_the_kernels(pair, monkeypatch):
    """repeated=True (the closed loop solves its model at every sample): auto keeps the
    compiled kernels where the rule would have chosen the tape."""
    from mpdopt_cli.backends import tape_backend

    _, preps, _ = pair
    monkeypatch.setattr(tape_backend, "auto_backend", lambda model, method="auto": "tape")
    problem = preps[1].problem
    assert api.Prepared(problem).backend.name == "tape"
    assert api.Prepared(problem, repeated=True).backend.name == "numba"


def test_background_compile_records_the_kernels_and_runs_once(pair, tmp_path, monkeypatch):
    """``mpdopt solve``'s detached compile after a solve on the tape: one process per
    file, overrides and method (a lock), none when turned off; the compile itself (run
    here in-process, on the fixture's model, whose kernels numba loads from the cache)
    records the kernels ready, so auto takes numba, and removes its lock."""
    import yaml

    from mpdopt_cli.backends.tape_backend import auto_backend
    from mpdopt_cli.commands import _compile_later

    name, preps, _ = pair
    data = copy.deepcopy(MODELS[name])
    file = tmp_path / "model.yaml"
    file.write_text(yaml.safe_dump(data, sort_keys=False))  # the same model: the same order
    method = preps[1].problem.solver.method
    started = []

    class Popen:
        def __init__(self, args, **kwargs):
            started.append((args, kwargs))
            self.pid = 4242

    monkeypatch.setattr(_compile_later.subprocess, "Popen", Popen)
    monkeypatch.setenv("MPDOPT_BACKGROUND_COMPILE", "0")
    assert _compile_later.start(file, [], method) is None and not started
    monkeypatch.setenv("MPDOPT_BACKGROUND_COMPILE", "1")
    assert _compile_later.start(file, ["parameters.g=2.0"], method) == 4242
    assert _compile_later.start(file, ["parameters.g=2.0"], method) is None  # under way
    ((args, kwargs),) = started
    assert args[1:3] == ["-m", "mpdopt_cli.commands._compile_later"]
    assert args[args.index("--set") + 1] == "parameters.g=2.0"
    assert kwargs["start_new_session"] and kwargs["stdout"] is _compile_later.subprocess.DEVNULL
    lock = Path(args[args.index("--lock") + 1])
    assert lock.is_file()

    shared = os.environ["MPDOPT_CACHE_DIR"]
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path / "fresh"))
    assert auto_backend(preps[1].compiled, method) == "tape"
    monkeypatch.setenv("MPDOPT_CACHE_DIR", shared)  # the compiled kernels are there
    from mpdopt_cli.backends.tape_backend import _ready_name
    (Path(shared) / _ready_name(preps[1].compiled, method)).unlink()
    assert auto_backend(preps[1].compiled, method) == "tape"
    assert _compile_later.main([str(file), "--method", method, "--lock", str(lock)]) == 0
    assert not lock.exists()
    assert auto_backend(preps[1].compiled, method) == "numba"


def _signatures():
    from mpdopt_cli.backends import tape_vm
    from mpdopt_cli.ddp import riccati

    funcs = dict(vars(tape_vm), riccati=riccati.riccati)
    return {name: len(f.signatures) for name, f in funcs.items() if hasattr(f, "signatures")}


def test_a_new_model_runs_ddp_compiling_nothing(pair, tmp_path, monkeypatch):
    """After the fixture's model, ddp on a model never seen (built in a cache folder of
    its own) compiles no new signature and writes no generated module or numba file."""
    import uuid

    _, preps, _ = pair
    api.solve(preps[0], method="ddp", max_iter=2)  # the interpreted kernels, loaded
    before = _signatures()
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path))
    data = copy.deepcopy(RESET)
    k = 1 + uuid.uuid4().int % 10 ** 6 / 10 ** 7  # a model no cache has met
    data["phases"][0]["dynamics"]["vy"] = f"u - g - {k!r}*vy*y"
    prep = api.Prepared(problem_from_dict(data))
    assert prep.backend.name == "tape" and prep.method == "ddp"  # both "auto"
    result = api.solve(prep, max_iter=5)
    assert result.nit >= 1 and np.isfinite(result.cost)
    assert _signatures() == before
    assert not {p for p in tmp_path.rglob("*") if p.suffix in (".nbi", ".nbc", ".py")}


def test_restarted_kernels_are_the_compiled_ones(pair):
    """From another start state, start time and step counts (the closed loop's
    restarts): the same numbers again, nothing rebuilt."""
    name, preps, kernels = pair
    P, n = len(preps[0].compiled.phases), preps[0].compiled.n
    steps = [3 + i for i in range(P)]
    moved = [k.restarted(np.linspace(0.1, 0.4, n), 0.35, steps) for k in kernels]
    assert moved[0].program is kernels[0].program and int(moved[0].offs[-1]) == sum(steps)
    got, want = (_outputs(k, p, seed=5) for k, p in zip(moved, preps))
    for a, b in zip(got, want):
        assert np.array_equal(np.asarray(a), np.asarray(b)), name
