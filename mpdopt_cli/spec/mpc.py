"""The ``[mpc]`` and ``[mpc.plant]`` tables: closed-loop model predictive control.

The models check what one table can check alone (types, signs, unknown
keys); :func:`check_mpc` checks what needs the whole problem (the names of
states and parameters, every expression through the whitelisted parser, and
that the sample time fits the phases' step grids), raising
:class:`~mpdopt_cli.errors.ProblemError` with the key path
(``mpc.plant.initial.thetta``).  This module imports nothing from
:mod:`~mpdopt_cli.spec.models`, which imports it.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from ..errors import ProblemError
from .expr import Expr

#: Relative slack of "a whole number of steps" (durations are decimals in a file).
WHOLE_TOL = 1e-9
#: Most samples of one loop (each is a solve).
MAX_SAMPLES = 1_000_000


#: A standard deviation: a finite number >= 0.
Sigma = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Plant(_Table):
    """The simulated plant: the problem's own model, with these changes."""

    parameters: dict[str, Expr] = Field(default_factory=dict, description=(
        "Parameters whose true value differs from [parameters] (model mismatch), by name; "
        "each may use earlier parameters, and parameters computed from it follow."))
    initial: dict[str, Expr] = Field(default_factory=dict, description=(
        "True initial state where it differs from [initial], by state name "
        "(expressions of parameters)."))
    disturbance: dict[str, Expr] = Field(default_factory=dict, description=(
        "Added to dx/dt of the named state: expressions of states, controls, "
        "parameters and t (absolute time)."))
    process_noise: dict[str, Sigma] = Field(default_factory=dict, description=(
        "Standard deviation σ by state: each sample adds N(0, σ² Ts) to that state."))
    measurement_noise: dict[str, Sigma] = Field(default_factory=dict, description=(
        "Standard deviation of the Gaussian noise on each measurement of the named state."))
    integrator: Literal["dop853", "rk4"] = Field("dop853", description=(
        '"dop853" (scipy solve_ivp, rtol 1e-9, atol 1e-12, controls held between '
        'updates) or "rk4" (one RK4 step per step of the model\'s own grid).'))
    seed: int = Field(0, ge=0, le=2**63 - 1, strict=True, description=(
        "Seed of the noise generator (numpy default_rng): the same seed gives the "
        "same loop, bit for bit."))


class Mpc(_Table):
    """Closed-loop model predictive control against a simulated plant (``mpdopt mpc``)."""

    sample_time: float = Field(gt=0, allow_inf_nan=False, strict=True, description=(
        "Ts > 0, seconds: the controller re-plans every Ts; a whole number of steps "
        "of every phase it samples in (no grid condition where a phase's end is a "
        "decision: a guard or an optimised duration)."))
    duration: float | None = Field(None, gt=0, allow_inf_nan=False, strict=True,
                                   description=(
        "Simulated time, seconds, a whole number of samples; default the problem's "
        "horizon (shrinking mode: at most the horizon; with a guard or an optimised "
        "duration the shrinking loop ends with the plant's last phase and this is unset)."))
    mode: Literal["shrinking", "receding"] = Field("shrinking", description=(
        '"shrinking": the end time is fixed and the horizon shrinks (finished phases '
        'dropped); "receding": every sample solves the whole problem from its time.'))
    max_iter: int = Field(20, ge=0, le=1_000_000_000, strict=True, description=(
        "Optimiser iterations per sample, warm-started from the previous plan "
        "shifted by Ts (the first plan, before the loop starts, is solved with "
        "[solver] max_iter)."))
    feedback: bool = Field(False, strict=True, description=(
        "Between samples apply u = u_plan + K (x - x_plan) with the feedback gains of "
        'the Newton step (method "ddp").'))
    plant: Plant = Field(default_factory=Plant, description="The simulated plant.")


# --- checks across the problem ------------------------------------------------------


def _unknown(kind: str, name: str, names: list[str], path: str, file: str | None) -> ProblemError:
    from ..errors import did_you_mean
    return ProblemError(f"unknown {kind} '{name}'{did_you_mean(name, names)}; the {kind}s "
                        f"are: {', '.join(names) or 'none'}", file=file, path=path)


def _whole(ratio: float) -> int | None:
    """round(ratio) when ratio is a whole number >= 1 (to WHOLE_TOL), else None."""
    k = round(ratio)
    if k >= 1 and abs(ratio - k) <= WHOLE_TOL * max(1.0, abs(ratio)):
        return int(k)
    return None


def check_mpc(problem: Any) -> Mpc:
    """Check the ``[mpc]`` table of a validated problem against the rest of it.

    Parameters
    ----------
    problem : Problem

    Returns
    -------
    Mpc
        The table.

    Raises
    ------
    ProblemError
        No ``[mpc]`` table; an unknown state or parameter name; an expression
        that does not parse or names something unknown; a sample time that
        is not a whole number of steps, a phase boundary that is not a
        sample time, or a duration that is not a whole number of samples
        (where no phase's end is a decision); with a guard or an optimised
        duration, what :func:`_check_decided` refuses (each naming the key
        concerned).
    """
    file = problem.source
    mpc = getattr(problem, "mpc", None)
    if mpc is None:
        raise ProblemError("the file has no [mpc] table; `mpdopt mpc` needs one "
                           "(at least `sample_time`)", file=file, path="mpc",
                           hint="add [mpc] with sample_time = <seconds> (see the "
                                "problem format, section 8)")
    plant = mpc.plant
    states, params = list(problem.states), list(problem.parameters)
    for key, table, names, kind in (("parameters", plant.parameters, params, "parameter"),
                                    ("initial", plant.initial, states, "state"),
                                    ("disturbance", plant.disturbance, states, "state"),
                                    ("process_noise", plant.process_noise, states, "state"),
                                    ("measurement_noise", plant.measurement_noise, states,
                                     "state")):
        for name in table:
            if name not in names:
                raise _unknown(kind, name, names, f"mpc.plant.{key}.{name}", file)
    plant_values(problem)  # every expression parses, every value is finite
    if any(getattr(ph, "guard", None) is not None or ph.optimize_duration
           for ph in problem.phases):
        # a guard's crossing (the plant's) or a commanded switch (the plan's) ends a phase
        _check_decided(problem, mpc)
    else:
        _check_grid(problem, mpc)
    return mpc


def _check_decided(problem: Any, mpc: Mpc) -> None:
    """What the loop of a problem with a decided phase end runs on.

    A phase whose end is a decision ends where the plant's guard crosses
    zero or where the latest plan says, so no grid condition applies: the
    controls are applied by time.  Shrinking: the loop ends where the
    plant's last phase ends (``duration`` cannot be set).  Receding: it runs
    ``duration`` (a whole number of samples); ``horizon`` is refused (once
    the plant has left a phase, what the remaining phases should sum to is
    not the file's).
    """
    file = problem.source
    Ts = mpc.sample_time
    if mpc.mode == "shrinking" and mpc.duration is not None:
        raise ProblemError("the loop ends where the plant's last phase ends (a phase's end "
                           "is a decision here: a guard or an optimised duration); "
                           "`duration` cannot be set in shrinking mode", file=file,
                           path="mpc.duration", hint='remove mpc.duration, or use '
                                                     'mode = "receding"')
    if mpc.mode == "receding":
        if problem.horizon is not None:
            raise ProblemError("in receding mode the durations cannot be held to a "
                               "`horizon` (the phases the plant has left are dropped, and "
                               "what the others should sum to is not the file's)",
                               file=file, path="horizon",
                               hint='remove horizon, or use mode = "shrinking"')
        duration = (math.fsum(ph.duration for ph in problem.phases) if mpc.duration is None
                    else mpc.duration)
        samples = _whole(duration / Ts)
        if samples is None:
            raise ProblemError(f"the duration {duration!r} s is not a whole number of "
                               f"samples (Ts = {Ts!r} s)", file=file,
                               path="mpc.duration" if mpc.duration is not None
                               else "mpc.sample_time")
        if samples > MAX_SAMPLES:
            raise ProblemError(f"{samples:,} samples; at most {MAX_SAMPLES:,}", file=file,
                               path="mpc.sample_time")


def _check_grid(problem: Any, mpc: Mpc) -> None:
    """Ts against the step grids and phase boundaries (docs/format.md §8)."""
    file = problem.source
    Ts = mpc.sample_time
    durations = [ph.duration for ph in problem.phases]
    horizon = math.fsum(durations)
    duration = horizon if mpc.duration is None else mpc.duration
    names = problem.phase_names
    if mpc.mode == "shrinking":
        if duration > horizon * (1 + WHOLE_TOL):
            raise ProblemError(f"{duration!r} s is longer than the horizon {horizon!r} s; "
                               "a shrinking horizon ends at the problem's end",
                               file=file, path="mpc.duration")
        start = 0.0
        for i, (ph, T) in enumerate(zip(problem.phases, durations)):
            if start >= duration * (1 - WHOLE_TOL):
                break
            h = T / ph.steps
            if _whole(Ts / h) is None:
                raise ProblemError(
                    f"Ts = {Ts!r} s is not a whole number of the steps of phase "
                    f"'{names[i]}' (h = {h!r} s)", file=file, path="mpc.sample_time",
                    hint=f"use a multiple of {h:g} s, or change phases[{i}].steps")
            end = start + T
            if end < duration * (1 - WHOLE_TOL) and _whole(end / Ts) is None:
                raise ProblemError(
                    f"the end of phase '{names[i]}' at t = {end!r} s is not a sample time "
                    f"(Ts = {Ts!r} s); in shrinking mode every phase boundary must be one",
                    file=file, path=f"phases[{i}].duration")
            start = end
    else:
        ph = problem.phases[0]
        h = durations[0] / ph.steps
        if _whole(Ts / h) is None or Ts > durations[0] * (1 + WHOLE_TOL):
            raise ProblemError(
                f"Ts = {Ts!r} s is not a whole number of the first phase's steps "
                f"(h = {h!r} s) within its duration", file=file, path="mpc.sample_time",
                hint=f"use a multiple of {h:g} s up to {durations[0]:g} s")
    samples = _whole(duration / Ts)
    if samples is None:
        raise ProblemError(f"the duration {duration!r} s is not a whole number of samples "
                           f"(Ts = {Ts!r} s)", file=file,
                           path="mpc.duration" if mpc.duration is not None else "mpc.sample_time")
    if samples > MAX_SAMPLES:
        raise ProblemError(f"{samples:,} samples; at most {MAX_SAMPLES:,}", file=file,
                           path="mpc.sample_time")


def plant_values(problem: Any) -> dict[str, Any]:
    """The plant's parameters, initial values and disturbances, parsed.

    Parameters are evaluated in file order, each from the plant's expression
    where ``[mpc.plant] parameters`` gives one, so a parameter computed from a
    changed one follows it.

    Returns
    -------
    dict
        ``parameters`` (name -> float, the plant's), ``initial`` (state ->
        float, only the states named), ``disturbance`` (state -> sympy
        expression of the state, control and time symbols, parameters
        substituted).
    """
    import sympy as sp

    from ..symbolic.model import T_SYMBOL
    from ..symbolic.parse import parse_expression

    file = problem.source
    plant = problem.mpc.plant
    known: dict[str, Any] = {}
    values: dict[str, float] = {}
    for name, source in problem.parameters.items():
        path = f"parameters.{name}"
        if name in plant.parameters:
            source, path = plant.parameters[name], f"mpc.plant.parameters.{name}"
        values[name] = _constant(parse_expression(source, known, file=file, path=path),
                                 file, path)
        known[name] = sp.Float(values[name])
    initial = {}
    for name, source in plant.initial.items():
        path = f"mpc.plant.initial.{name}"
        initial[name] = _constant(parse_expression(source, known, file=file, path=path),
                                  file, path)
    symbols = {s: sp.Symbol(s, real=True) for s in list(problem.states) + list(problem.controls)}
    disturbance = {}
    for name, source in plant.disturbance.items():
        disturbance[name] = parse_expression(source, {**known, **symbols, "t": T_SYMBOL},
                                             file=file, path=f"mpc.plant.disturbance.{name}")
    return {"parameters": values, "initial": initial, "disturbance": disturbance}


def _constant(expr: Any, file: str | None, path: str) -> float:
    import sympy as sp
    value = complex(sp.N(expr, 17))
    if value.imag != 0.0 or not math.isfinite(value.real):
        raise ProblemError(f"does not evaluate to a finite real number (got {value})",
                           file=file, path=path)
    return float(value.real)
