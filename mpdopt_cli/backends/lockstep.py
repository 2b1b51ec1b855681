"""Lock-step batching: solves of one model evaluate their sweeps together.

The reference backend's sweep costs about as much for one trajectory as for
sixty-four: its time is numpy's overhead per array operation (a few µs, a few
hundred operations per RK4 step), not arithmetic (``make bench``, table 6).
Solves that share a model, such as the runs of a parameter sweep or the
starts of a multi-start, each run in their own thread with their own
optimiser, unchanged; their backends hand every real evaluation to a shared
:class:`Group`, which waits until each member solve has one pending and then
evaluates them all in one :meth:`NumpyBackend.evaluate_batch`, one row per
solve (its own controls, durations, parameters and initial state).

Batching changes when a sweep runs, not what it computes: a row of the
batched sweep is the single sweep's arithmetic, so every solve takes the same
path as it would alone (tested).  Only a solve inside :meth:`LockstepBackend.member`
is waited for (registered from its first evaluation to its last, so a member
busy writing figures never stalls the others); every other call, and every
complex-step one, goes straight to the backend.

A solve joins a session through the backend it is prepared with:
``make_backend("numpy", model, batch=session)`` returns a member backend of
the session's group for that model (``prepare(problem, batch=session)``
passes it there); nothing global makes a backend a member.

>>> with lockstep.session() as batch:     # doctest: +SKIP
...     backends = [make_backend("numpy", model, batch=batch) for _ in runs]
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from .base import Evaluation
from .numpy_backend import NumpyBackend, row


@dataclass
class _Request:
    controls: list[np.ndarray]
    durations: np.ndarray
    p: np.ndarray
    x0: np.ndarray
    gradient: bool
    t0: float = 0.0
    node_terms: object = None


@dataclass
class Stats:
    """What a group did: ``requests`` evaluations in ``sweeps`` batched sweeps."""

    requests: int = 0
    sweeps: int = 0
    largest: int = 0
    sizes: dict[int, int] = field(default_factory=dict)

    @property
    def mean(self) -> float:
        """Trajectories per sweep."""
        return self.requests / self.sweeps if self.sweeps else 0.0


class Group:
    """The solves of one model (same expressions, steps and time weight).

    Parameters
    ----------
    backend : NumpyBackend
        Evaluates the batches (any member's model: they are the same code).
    session : Session
        Whose stop flag interrupts every member.
    """

    def __init__(self, backend: NumpyBackend, session: Session) -> None:
        self.backend = backend
        self.session = session
        self.stats = Stats()
        self._cond = threading.Condition()
        self._live: set[int] = set()
        self._pending: dict[int, _Request] = {}
        self._done: dict[int, Evaluation | BaseException] = {}

    def join(self) -> None:
        with self._cond:
            self._live.add(threading.get_ident())

    def leave(self) -> None:
        with self._cond:
            self._live.discard(threading.get_ident())
            self._run_if_ready()

    def is_member(self) -> bool:
        return threading.get_ident() in self._live

    def submit(self, request: _Request) -> Evaluation:
        """Queue one evaluation and wait until the batch that holds it has run."""
        me = threading.get_ident()
        with self._cond:
            if self.session.stopped:
                # Interrupt this solve once; what it evaluates after (its
                # results) runs alone, so the others are not waited for.
                self._live.discard(me)
                self._run_if_ready()
                raise KeyboardInterrupt
            self._pending[me] = request
            self._run_if_ready()
            while me not in self._done:
                self._cond.wait()
            out = self._done.pop(me)
        if isinstance(out, BaseException):
            raise out
        return out

    def _run_if_ready(self) -> None:
        """Evaluate the pending requests once every live member has one (lock held)."""
        if not self._pending or not self._live <= set(self._pending):
            return
        ids = sorted(self._pending)  # a fixed row order
        requests = [self._pending.pop(i) for i in ids]
        try:
            outs: list = self._evaluate(requests)
        except BaseException as exc:  # noqa: BLE001 - every waiting member sees it
            outs = [exc] * len(requests)
        self._done.update(zip(ids, outs))
        s = self.stats
        s.requests += len(requests)
        s.sweeps += 1
        s.largest = max(s.largest, len(requests))
        s.sizes[len(requests)] = s.sizes.get(len(requests), 0) + 1
        self._cond.notify_all()

    def _evaluate(self, requests: list[_Request]) -> list[Evaluation]:
        # Restarted members may have other step counts: one batch per shape.
        shapes: dict[tuple, list[int]] = {}
        for j, r in enumerate(requests):
            shapes.setdefault(tuple(np.shape(c) for c in r.controls), []).append(j)
        outs: list = [None] * len(requests)
        for rows in shapes.values():
            part = [requests[j] for j in rows]
            for j, ev in zip(rows, self._evaluate_same(part)):
                outs[j] = ev
        return outs

    def _evaluate_same(self, requests: list[_Request]) -> list[Evaluation]:
        P = len(requests[0].controls)
        controls = [np.stack([r.controls[i] for r in requests]) for i in range(P)]
        T = np.stack([r.durations for r in requests])
        hooks = [r.node_terms for r in requests]
        ev = self.backend.evaluate_batch(
            controls, T, np.stack([r.p for r in requests]),
            x0=np.stack([r.x0 for r in requests]),
            t0=np.array([r.t0 for r in requests], float),
            gradient=any(r.gradient for r in requests),
            node_terms=hooks if any(h is not None for h in hooks) else None)
        return [row(ev, b, r.durations, self.backend.model, gradient=r.gradient, t0=r.t0)
                for b, r in enumerate(requests)]


class LockstepBackend(NumpyBackend):
    """The reference backend of one solve, batching its sweeps with its group's.

    Its real evaluations inside :meth:`member` wait for the group's batch;
    every other one (outside the block, or complex) runs alone.
    """

    def __init__(self, model, group: Group) -> None:
        super().__init__(model)
        self.group = group

    @contextmanager
    def member(self):
        """Count the calling thread's solve as a member of the group while the block runs."""
        self.group.join()
        try:
            yield self
        finally:
            self.group.leave()

    def evaluate(self, controls, durations, p=None, *, gradient=True, node_terms=None):
        p = self.model.p if p is None else np.asarray(p)
        durations = np.asarray(durations)
        if (not self.group.is_member() or np.iscomplexobj(durations) or np.iscomplexobj(p)
                or any(np.iscomplexobj(c) for c in controls)):
            return super().evaluate(controls, durations, p, gradient=gradient,
                                    node_terms=node_terms)
        return self.group.submit(_Request([np.asarray(c) for c in controls], durations,
                                          p, self.x0, gradient, self.t0, node_terms))


class Session:
    """The groups of one lock-step run, keyed by what makes two models share code."""

    def __init__(self) -> None:
        self.groups: dict[tuple, Group] = {}
        self.stopped = False
        self._lock = threading.Lock()

    def backend(self, model) -> LockstepBackend:
        """A backend for one solve of ``model``, in the group of the models that share its code."""
        key = (model.key, tuple(ph.steps for ph in model.phases),
               float(model.symbolic.time_weight))
        with self._lock:
            group = self.groups.get(key)
            if group is None:
                group = self.groups[key] = Group(NumpyBackend(model), self)
        return LockstepBackend(model, group)

    def stop(self) -> None:
        """Interrupt every member at its next evaluation (and wake those waiting)."""
        self.stopped = True
        for group in list(self.groups.values()):
            with group._cond:
                group._cond.notify_all()

    @property
    def stats(self) -> Stats:
        """All groups together."""
        total = Stats()
        for g in self.groups.values():
            total.requests += g.stats.requests
            total.sweeps += g.stats.sweeps
            total.largest = max(total.largest, g.stats.largest)
            for k, v in g.stats.sizes.items():
                total.sizes[k] = total.sizes.get(k, 0) + v
        return total


@contextmanager
def session():
    """A new :class:`Session` for the block's solves.

    Each solve joins it explicitly, ``make_backend("numpy", model,
    batch=session)`` (or ``prepare(problem, batch=session)``).
    """
    yield Session()
