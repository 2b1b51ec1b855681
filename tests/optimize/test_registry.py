"""The one method registry, the one loop and the contract between them.

Every entry of :data:`mpdopt_cli.optimize.METHODS` (ddp included) is a
:class:`~mpdopt_cli.optimize.base.Method` run by
:func:`~mpdopt_cli.optimize.base.run`: the loop's own outcomes (the
callback's stop, the iteration limit, an interrupt, the start's stop test)
read the same for all of them.  An argument or option a method does not
take is an error, never dropped.  The problems are tiny and on the tape
backend, so nothing is compiled per model.
"""

import numpy as np
import pytest

from tests.helpers import prepared, problem_dict
from mpdopt_cli import choices, solve
from mpdopt_cli.api import decision_bounds
from mpdopt_cli.ddp.riccati import shifted_newton_step
from mpdopt_cli.errors import ProblemError
from mpdopt_cli.optimize import METHODS, OPTIONS, minimize
from mpdopt_cli.optimize.base import Accepted, Box, Method, run
from mpdopt_cli.ddp.method import INERTIA, stagewise_for


@pytest.fixture(scope="module")
def prep():
    return prepared(problem_dict(1), backend="tape")


def _arguments(name, prep):
    """What a solve passes the method ``name`` beyond the loop's arguments."""
    return {"hessp": prep.layout.hessp} if name == "newton-cg" else {}


def test_the_registry_is_the_spec_literal_and_every_entry_a_method():
    assert choices.METHOD_NAMES == ("auto", *METHODS)
    for name, cls in METHODS.items():
        assert issubclass(cls, Method) and cls.name == name
        assert cls.options <= set(OPTIONS), name
        assert cls.__doc__ and cls.step is not Method.step and cls.start is not Method.start


@pytest.mark.parametrize("name", list(METHODS))
def test_every_method_stops_where_the_callback_says(prep, name):
    seen = []

    def callback(state):
        seen.append((state.nit, state.fun, state.step))
        if state.nit == 2:
            raise StopIteration

    w0 = prep.layout.initial()
    res = minimize(prep.layout, w0, method=name, callback=callback, gtol=0.0, tol=0.0,
                   **_arguments(name, prep))
    assert (res.cause, int(res.status), res.nit) == ("callback", 3, 2)
    assert [s[0] for s in seen] == [1, 2]
    assert res.cost_history[1:] == [s[1] for s in seen]
    assert res.step_history == [s[2] for s in seen]
    # the cost it reports is the cost at the point it returns (independent evaluation)
    assert res.fun == pytest.approx(prep.layout.cost(res.x), rel=1e-12)
    assert res.cost_history[0] == pytest.approx(prep.layout.cost(w0), rel=1e-12)
    assert res.cost_history[2] < res.cost_history[0]


@pytest.mark.parametrize("name", list(METHODS))
def test_every_method_has_the_loops_iteration_limit_and_interrupt(prep, name):
    w0 = prep.layout.initial()
    kw = _arguments(name, prep)
    none = minimize(prep.layout, w0, method=name, max_iter=0, **kw)
    assert (none.cause, none.nit, none.cost_history) == ("max_iter", 0, [none.fun])
    assert np.array_equal(none.x, w0)
    three = minimize(prep.layout, w0, method=name, max_iter=3, gtol=0.0, tol=0.0, **kw)
    assert (three.cause, three.nit, len(three.cost_history)) == ("max_iter", 3, 4)

    def interrupt(state):
        raise KeyboardInterrupt

    stopped = minimize(prep.layout, w0, method=name, callback=interrupt, **kw)
    assert (stopped.cause, int(stopped.status), stopped.nit) == ("interrupted", 3, 1)
    assert stopped.method == name


def test_an_argument_or_option_ddp_does_not_read_is_an_error(prep):
    w0 = prep.layout.initial()
    with pytest.raises(ValueError, match="method 'ddp' takes no argument 'line_search'"):
        minimize(prep.layout, w0, method="ddp", line_search="wolfe")
    with pytest.raises(ValueError, match="option 'c2' does not apply to method 'ddp'"):
        minimize(prep.layout, w0, method="ddp", options={"c2": 0.5})
    with pytest.raises(ValueError, match="method 'lbfgs' takes no argument 'gains'"):
        minimize(prep.layout, w0, method="lbfgs", gains=True)
    with pytest.raises(ValueError, match="pass its Layout"):
        minimize(prep.layout.fun, w0, method="ddp")


def test_ddp_reads_its_options(prep):
    """c1 is ddp's sufficient decrease: a larger one accepts fewer steps, so the
    same iterations cost more rollouts (nfev), from the same start."""
    w0 = prep.layout.initial()
    loose = minimize(prep.layout, w0, method="ddp", max_iter=4, gtol=0.0, tol=0.0,
                     options={"c1": 1e-4})
    strict = minimize(prep.layout, w0, method="ddp", max_iter=4, gtol=0.0, tol=0.0,
                      options={"c1": 0.999999})
    assert loose.nit == 4
    assert strict.nfev > loose.nfev or strict.nit < loose.nit


def test_a_file_whose_line_search_ddp_does_not_take_solves_with_ddp():
    data = problem_dict(1)
    data["solver"] = {"line_search": "armijo", "memory": 5}
    res = solve(prepared(data, backend="tape"), method="ddp", continuation=[])
    assert res.success and res.method == "ddp" and res.line_search == "rollout"


def test_ddp_asked_where_it_does_not_apply_says_why():
    # bounded smoothed controls are optimised as node values: not ddp's inputs
    prep = prepared(problem_dict(1, smoothing=True, bounded=True), backend="tape")
    assert METHODS["ddp"].applicable(prep.layout) is not None
    assert prep.resolve("auto") == "lbfgs"
    with pytest.raises(ProblemError, match='method "ddp" does not apply') as info:
        minimize(prep.layout, prep.layout.initial(), method="ddp",
                 bounds=decision_bounds(prep))
    assert info.value.path == "solver.method"


def test_the_kernels_are_the_methods_not_an_attribute_of_the_layout(prep):
    kern = stagewise_for(prep.layout)
    assert stagewise_for(prep.layout) is kern
    assert not any(k.startswith("_stagewise") for k in vars(prep.layout))
    other = prep.layout.restart(steps=[4])
    again = stagewise_for(other)
    assert again is not kern and stagewise_for(other) is again  # its own buffers, kept


@pytest.mark.parametrize("last", [0.0, 0.3])
def test_the_durations_shift_follows_the_one_schedule(last):
    """The least δ of INERTIA's sequence that makes diag(-0.5, 1) + δI positive
    definite is the δ the compiled durations' step takes."""
    expected, delta = None, 0.0
    while expected is None:
        delta = INERTIA.after(delta, last)
        if delta > 0.5:
            expected = delta
    M = np.diag([-0.5, 1.0])
    dz = np.empty(2)
    got = shifted_newton_step(M, np.array([1.0, 1.0]), last, INERTIA.constants(), dz)
    assert got == expected
    np.testing.assert_allclose((M + got * np.eye(2)) @ dz, [-1.0, -1.0], rtol=1e-12)


class _Halving(Method):
    """A toy method on f = |x|^2 / 2: x_{k+1} = x_k / 2, and a failure at x_k < 0.1."""

    name = "halving"

    def __init__(self):
        self.starts = 0

    def start(self, x):
        self.starts += 1
        return x, 0.5 * float(x @ x), x.copy()

    def step(self, state):
        if np.max(state.x) < 0.1:
            return "line_search", dict(nit=state.nit, reason="toy", gnorm=state.gnorm)
        x = state.x / 2
        return Accepted(x=x, f=0.5 * float(x @ x), g=x.copy(), alpha=0.5)

    def extras(self):
        return dict(nfev=7, line_search="none", own=True)


def test_the_loop_runs_a_method_by_its_contract():
    toy = _Halving()
    box = Box(2)
    res = run(toy, np.array([1.0, 2.0]), box=box, max_iter=100, tol=0.0, gtol=0.0)
    # 1, 2 -> 1/32, 1/16 after 5 halvings, then the method's own failure
    assert toy.starts == 1 and res.nit == 5 and res.cause == "line_search"
    assert "toy" in res.message and int(res.status) == 2
    np.testing.assert_array_equal(res.x, [1 / 32, 1 / 16])
    assert res.cost_history == [0.5 * (1 + 4) / 4 ** k for k in range(6)]
    assert (res.nfev, res.own, res.line_search, res.method) == (7, True, "none", "halving")
    # the loop's gradient test at the scale of the start, |g0| = 2: |g3| = 1/4 < 2 * 0.2
    res = run(_Halving(), np.array([1.0, 2.0]), box=box, max_iter=100, tol=0.0, gtol=0.2)
    assert res.cause == "gtol_scaled" and res.nit == 3


def test_an_interrupt_in_ddps_first_rollout_ends_the_run_as_interrupted(prep, monkeypatch):
    """The loop owns the start too: a stop there is a result (status 3) at the
    start, as for the line-search methods, not an exception out of the run."""
    def stop(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(stagewise_for(prep.layout), "rollout", stop)
    w0 = prep.layout.initial()
    res = minimize(prep.layout, w0, method="ddp")
    assert (res.cause, int(res.status), res.nit, res.cost_history) == ("interrupted", 3, 0, [])
    np.testing.assert_array_equal(res.x, w0)
    assert res.gains is None


def test_a_solves_run_gives_each_method_its_own_arguments_and_no_unknown_one(prep):
    from mpdopt_cli.api import _minimize

    run = dict(method="ddp", line_search="wolfe", max_iter=2, tol=0.0, gtol=0.0,
               stop="stationary", memory=30, bounds=None, fun_only=prep.layout.cost,
               hessp=None)
    w0 = prep.layout.initial()
    assert _minimize(prep.layout, w0, None, run).nit == 2
    assert _minimize(prep.layout, w0, None, {**run, "method": "lbfgs"}).line_search == "wolfe"
    with pytest.raises(ValueError, match="no optimiser takes"):
        _minimize(prep.layout, w0, None, {**run, "restarts": 3})
