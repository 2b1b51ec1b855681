"""Lock-step batching: solves of one model share their sweeps, not their results.

The reference here is each solve run alone on the numpy backend: a row of a
batched sweep is that sweep's arithmetic, so a lock-step solve must take the
same path (same iterations, same iterate to the last bit), and a batch that
did not actually batch would show in the group's counts.
"""

import threading

import numpy as np
import pytest

from tests.helpers import prepared, problem_dict, random_w
from mpdopt_cli import solve, solve_many
from mpdopt_cli.backends import lockstep, make_backend
from mpdopt_cli.backends.numpy_backend import row
from mpdopt_cli.errors import ProblemError
from mpdopt_cli.spec import problem_from_dict


def _problem(a=1.3, th0=0.4, steps=6, phases=2):
    data = problem_dict(phases=phases)
    data["parameters"]["a"] = a
    data["initial"]["th"] = th0
    data["phases"][0]["steps"] = steps
    data["solver"] = {"method": "lbfgs", "max_iter": 60, "gtol": 1e-9, "tol": 0,
                      "continuation": [0.01]}
    return problem_from_dict(data)


def test_rows_with_their_own_parameters_and_initial_states():
    """evaluate_batch with one p and x0 per row = each trajectory alone."""
    preps = [prepared(problem_dict(phases=2) | {"parameters": {"a": a, "c": "a/10"},
                                                "initial": {"th": th, "w": -0.2}})
             for a, th in ((1.3, 0.4), (0.7, -0.1), (2.0, 1.2))]
    ws = [random_w(p, seed=k) for k, p in enumerate(preps)]
    splits = [p.layout.split(w) for p, w in zip(preps, ws)]
    U = [np.stack([s[0][i] for s in splits]) for i in range(2)]
    T = np.stack([s[1] for s in splits])
    backend = preps[0].backend
    ev = backend.evaluate_batch(U, T, np.stack([p.compiled.p for p in preps]),
                                x0=np.stack([p.compiled.x0 for p in preps]))
    for b, (prep, (Ub, Tb)) in enumerate(zip(preps, splits)):
        alone = prep.backend.evaluate(Ub, Tb)
        mine = row(ev, b, Tb, backend.model)
        assert mine.cost == alone.cost
        for g, h in zip(mine.grad_u, alone.grad_u):
            np.testing.assert_array_equal(g, h)
        np.testing.assert_array_equal(mine.grad_T, alone.grad_T)
        np.testing.assert_array_equal(mine.states[1], alone.states[1])


def test_a_row_that_blows_up_names_its_own_failure():
    prep = prepared(problem_dict(phases=2))
    U, T = prep.layout.split(random_w(prep))
    wild = [u.copy() for u in U]
    wild[1][2] = 1e200  # phase 2, third step: the state overflows from there
    ev = prep.backend.evaluate_batch([np.stack([a, b]) for a, b in zip(U, wild)],
                                     np.stack([T, T]))
    assert row(ev, 0, T, prep.compiled).failure is None
    failure = row(ev, 1, T, prep.compiled).failure
    assert failure["phase"] == "p2" and failure["node"] == 3
    assert failure["time"] == pytest.approx(T[0] + 3 * T[1] / prep.compiled.phases[1].steps)
    assert np.isfinite(ev.cost[0]) and ev.cost[1] == np.inf


def test_lockstep_solves_are_the_solves_alone():
    """A sweep over a parameter and the initial state: same path, batched sweeps."""
    problems = [_problem(a=a, th0=th) for a, th in ((1.3, 0.4), (0.9, 0.1), (1.6, -0.3))]
    alone = [solve(p, backend="numpy") for p in problems]
    together = solve_many(problems, backend="numpy")
    for r, s in zip(alone, together):
        assert (s.nit, s.nfev, s.status) == (r.nit, r.nfev, r.status)
        assert s.cost == r.cost
        np.testing.assert_array_equal(s.u, r.u)


def test_multistart_of_one_problem_through_inits():
    problem = _problem()
    from mpdopt_cli.api import prepare
    size = prepare(problem, backend="numpy").layout.size
    inits = [np.full(size, v) for v in (-0.5, 0.0, 0.8)]
    together = solve_many([problem] * 3, inits=inits, backend="numpy")
    for init, s in zip(inits, together):
        r = solve(problem, backend="numpy", init=init)
        assert (s.cost, s.nit) == (r.cost, r.nit)
    with pytest.raises(ProblemError, match="2 initial guesses for 3 problems"):
        solve_many([problem] * 3, inits=inits[:2], backend="numpy")


def test_groups_part_by_model_and_count_the_batching():
    """Two step counts make two groups; each batches its own members' sweeps."""
    problems = [_problem(a=a, steps=s) for s in (6, 8) for a in (1.0, 1.2, 1.4)]
    with lockstep.session() as session:
        preps = [_prepare(p, session) for p in problems]
        results = _in_threads([lambda p=p: solve(p) for p in preps])
    alone = [solve(p, backend="numpy") for p in problems]
    assert [r.cost for r in results] == [r.cost for r in alone]
    assert [r.nit for r in results] == [r.nit for r in alone]
    assert len(session.groups) == 2
    assert {id(p.backend.group) for p in preps[:3]} != {id(p.backend.group) for p in preps[3:]}
    for k, group in enumerate(session.groups.values()):
        stats = group.stats
        # Every evaluation of every member went through its group ...
        assert stats.requests == sum(r.nfev for r in results[3 * k:3 * k + 3])
        # ... and most sweeps held all three members (they end at different
        # iterations, and the first ones start while others still compile).
        assert stats.largest == 3
        assert stats.mean > 2.0


def test_stop_interrupts_every_member():
    problems = [_problem(a=a) for a in (1.0, 1.5)]
    with lockstep.session() as session:
        preps = [_prepare(p, session) for p in problems]

        def stop_after_two(state):
            if state.nit >= 2:
                session.stop()

        results = _in_threads([lambda: solve(preps[0], callback=stop_after_two),
                               lambda: solve(preps[1])])
    for r in results:
        assert r.status == 3 and "interrupted" in r.message
        assert np.isfinite(r.cost)  # the results of an interrupted solve are still written


def test_outside_a_session_numpy_is_the_plain_backend():
    prep = prepared(problem_dict())
    backend = make_backend("numpy", prep.compiled)
    assert not isinstance(backend, lockstep.LockstepBackend)


def _prepare(problem, session):
    from mpdopt_cli.api import prepare
    return prepare(problem, backend="numpy", batch=session)


def _in_threads(fns):
    out = [None] * len(fns)
    errors = []

    def run(k, fn):
        try:
            out[k] = fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(k, fn)) for k, fn in enumerate(fns)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
        assert not t.is_alive(), "a lock-step member never finished"
    if errors:
        raise errors[0]
    return out
