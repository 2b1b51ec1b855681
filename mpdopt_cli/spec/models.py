"""The problem file as pydantic models: the one source of truth of its keys.

Every model forbids unknown keys and every field has a description; the JSON
Schema (``mpdopt schema``) and the key table of the README are generated from
these models. Checks that need more than one key (the dynamics must name
every state, weights must fit the state count, ...) are the model validators
at the bottom of this module; they raise
:class:`~mpdopt_cli.errors.ProblemError` with a key path relative to the model
that the loader joins to pydantic's location.
"""

from __future__ import annotations

import math
import numbers
from typing import Annotated, Any, Literal

from pydantic import (BaseModel, ConfigDict, Discriminator, Field, PlainValidator,
                      PrivateAttr, Strict, Tag, WithJsonSchema, field_validator,
                      model_validator)

from ..choices import (BACKEND_NAMES, LINE_SEARCH_NAMES, METHOD_NAMES, RESERVED_NAMES,
                       STOP_NAMES)
from ..errors import ProblemError, did_you_mean
from .expr import _EXPR_SCHEMA, _NUMBER_SCHEMA, Expr, _check_expr
from .matrices import is_number, normalize_matrix_spec, show_value
from .mpc import Mpc


def _check_bound(value: Any) -> float | int | str:
    # A bound may be infinite (no bound on that side); NaN is never a bound.
    if is_number(value) and not isinstance(value, numbers.Integral):
        x = float(value)
        if math.isnan(x):
            raise ProblemError("expected a number, inf, -inf or an expression string, got nan")
        if math.isinf(x):
            return x
    return _check_expr(value)


#: A bound of a hard constraint: a number (``inf`` / ``-inf`` allowed) or an
#: expression of parameters.
BoundExpr = Annotated[float | int | str, PlainValidator(_check_bound),
                      WithJsonSchema(_EXPR_SCHEMA)]

#: A weight: scalar (times identity), list (diagonal) or list of lists (full, symmetric).
MatrixSpec = Annotated[
    float | int | list[float] | list[list[float]],
    PlainValidator(normalize_matrix_spec),
    WithJsonSchema({"anyOf": [
        _NUMBER_SCHEMA,
        {"type": "array", "items": _NUMBER_SCHEMA},
        {"type": "array", "items": {"type": "array", "items": _NUMBER_SCHEMA}},
    ]}),
]

#: A finite number (an int is accepted, a bool or a string is not).
Real = Annotated[float, Strict(), Field(allow_inf_nan=False)]
#: A number that may be infinite (``inf`` / ``-inf`` in TOML, ``.inf`` in YAML).
ExtendedReal = Annotated[float, Strict()]
Int = Annotated[int, Strict()]
Identifier = Annotated[str, Strict()]

# --- What a file may ask for ------------------------------------------------------
# Each limit keeps a value inside what the later code can hold or afford; the
# README's key table states them.  Step counts and iteration limits become
# 64-bit integers in compiled code and sizes of arrays, far above these.

#: Longest phase name, in characters (it labels figures, tables and files).
MAX_NAME_LENGTH = 64
#: Most RK4 steps of one phase (the memory limit below binds first beyond n = 1).
MAX_STEPS = 10_000_000
#: Largest iteration limit.
MAX_ITER = 1_000_000_000
#: Largest L-BFGS memory (pairs of vectors of the decision's size).
MAX_MEMORY = 1000
#: Most frames per second of the animation, and most frames in all.
MAX_FPS = 100
MAX_FRAMES = 10_000
#: Memory the arrays of one solve may take, in bytes (see trajectory_bytes).
MAX_TRAJECTORY_BYTES = 2 * 1024**3


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Smoothing(_Table):
    """Control smoothing by state augmentation: the decision variable is v = du/dt."""

    enabled: bool = Field(False, strict=True, description=(
        "Smooth the controls: u becomes a state with du/dt = v and v is optimised."))
    initial: dict[str, Expr] = Field(default_factory=dict, description=(
        "u(0) of each control, by name; controls not named here start at 0."))
    Qv: MatrixSpec = Field(1e-2, description=(
        "Running weight on v = du/dt: scalar, diagonal list or m x m matrix; "
        "positive definite when smoothing is enabled."))


class Descriptor(_Table):
    """Descriptor form of the dynamics: E(x) dx/dt = N(x, u, t)."""

    mass_matrix: list[list[Expr]] = Field(description=(
        "E(x): n x n expressions, row by row, nonsingular along the trajectory."))
    rhs: list[Expr] = Field(description="N(x, u, t): n expressions, in state order.")


class Cost(_Table):
    """Running and terminal cost of a phase; every term defaults to 0."""

    Qx: MatrixSpec = Field(0, description=(
        "Running weight on the states, 1/2 x'Qx x: scalar, diagonal list or n x n matrix."))
    Qu: MatrixSpec = Field(0, description=(
        "Running weight on the controls, 1/2 u'Qu u: scalar, diagonal list or m x m matrix."))
    running: Expr = Field(0, description=(
        "Extra running cost expression, added to the quadratic terms."))
    terminal: Expr = Field(0, description=(
        "Extra cost at the phase's last node (a Mayer term)."))


class PointConstraint(_Table):
    """A penalty 1/2 f'Qf at the end of the phase, or with ``hard = true`` the equality f = 0."""

    f: list[Expr] = Field(min_length=1, description=(
        "Expressions of states, controls, parameters and t, driven to 0 at the phase's end."))
    Q: MatrixSpec = Field(description=(
        "Penalty weight: scalar, diagonal list or len(f) x len(f) matrix; with hard = true "
        "the starting penalty weight of the equality (not a cost)."))
    hard: bool = Field(False, strict=True, description=(
        "Enforce f = 0 exactly at the phase's last node (a hard constraint) instead of "
        "the penalty 1/2 f'Qf."))

    @model_validator(mode="after")
    def _q_fits_f(self) -> "PointConstraint":
        from .matrices import as_matrix
        as_matrix(self.Q, len(self.f), path="Q", definite=False,
                  what="one per entry of f")
        return self


class PathConstraint(_Table):
    """A hard constraint lower <= g(x, u, t) <= upper at every node of the phase."""

    name: str | None = Field(None, min_length=1, max_length=MAX_NAME_LENGTH, strict=True,
                             description=(
        'Name of the constraint; default "<phase name>.path<j>", j from 1; at most '
        f'{MAX_NAME_LENGTH} characters.'))
    expr: Expr = Field(description=(
        "g: an expression of states, controls, parameters and t."))
    lower: BoundExpr | None = Field(None, description=(
        "Lower bound: a number (-inf for none) or an expression of parameters; "
        "at least one of lower and upper."))
    upper: BoundExpr | None = Field(None, description=(
        "Upper bound: a number (inf for none) or an expression of parameters; "
        "at least one of lower and upper."))

    @model_validator(mode="after")
    def _some_bound(self) -> "PathConstraint":
        if self.lower is None and self.upper is None:
            raise ProblemError("a path constraint needs at least one of `lower` and "
                               "`upper`", path="upper")
        for key in ("lower", "upper"):
            value = getattr(self, key)
            if isinstance(value, float) and math.isinf(value) and (value > 0) == (key == "lower"):
                raise ProblemError(f"{key} = {value!r} leaves no feasible value", path=key)
        low, high = self.lower, self.upper
        if is_number(low) and is_number(high) and not low <= high:
            raise ProblemError(f"need lower <= upper, got [{low!r}, {high!r}]", path="lower")
        return self


class Phase(_Table):
    """One phase of the horizon, in time order."""

    name: str | None = Field(None, min_length=1, max_length=MAX_NAME_LENGTH, strict=True,
                             description=(
        'Name of the phase; default "phase1", "phase2", ... by position; at most '
        f'{MAX_NAME_LENGTH} characters.'))
    duration: float = Field(gt=0, allow_inf_nan=False, strict=True, description=(
        "Length of the phase, seconds (> 0); the initial guess when optimised."))
    steps: int = Field(ge=1, le=MAX_STEPS, strict=True, description=(
        f"RK4 steps in the phase (integer, 1 to {MAX_STEPS:,}); the step is duration/steps. "
        "All phases' steps together must also fit the memory limit (see the README)."))
    dynamics: dict[str, Expr] | None = Field(None, description=(
        "Explicit dynamics dx/dt = f(x, u, t): one expression per state, by name. "
        "Exactly one of dynamics and descriptor."))
    descriptor: Descriptor | None = Field(None, description=(
        "Descriptor dynamics E(x) dx/dt = N(x, u, t). Exactly one of dynamics and descriptor."))
    cost: Cost = Field(default_factory=Cost, description="Running and terminal cost of the phase.")
    point_constraint: PointConstraint | None = Field(None, description=(
        "Optional penalty 1/2 f'Qf at the end of the phase (with hard = true: f = 0)."))
    path_constraints: list[PathConstraint] = Field(default_factory=list, description=(
        "Hard constraints lower <= g(x, u, t) <= upper at every node of the phase."))
    optimize_duration: bool = Field(False, strict=True, description=(
        "Optimise the duration together with the controls (the step count is kept)."))
    duration_bounds: tuple[Real, Real] | None = Field(None, description=(
        "[lower, upper] of an optimised duration, seconds; 0 < lower <= upper; "
        "required when optimize_duration = true and ignored otherwise."))
    guard: Expr | None = Field(None, description=(
        "State-triggered end: the phase runs while g > 0 and ends when g reaches 0 (an "
        "expression of states, parameters and t, not of controls); makes the duration a "
        "decision variable and needs duration_bounds."))
    reset: dict[str, Expr] | None = Field(None, description=(
        "x+ = R(x-): this phase's start state from the previous phase's end state, by state "
        "name (expressions of the previous phase's end states, parameters and t, not of "
        "controls); states not named are continuous. Not on the first phase."))

    @model_validator(mode="after")
    def _one_dynamics_form(self) -> "Phase":
        if self.guard is not None:
            # A guard decides when the phase ends: the duration is a decision.
            if "optimize_duration" in self.model_fields_set and not self.optimize_duration:
                raise ProblemError("optimize_duration = false contradicts the guard: a "
                                   "guarded phase's duration is a decision variable",
                                   path="optimize_duration")
            if self.duration_bounds is None:
                raise ProblemError("missing required key: `duration_bounds` is needed "
                                   "with a guard", path="duration_bounds")
            self.optimize_duration = True
        if self.dynamics is not None and self.descriptor is not None:
            raise ProblemError("both `dynamics` and `descriptor` are given; "
                               "a phase needs exactly one of them")
        if self.dynamics is None and self.descriptor is None:
            raise ProblemError("neither `dynamics` nor `descriptor` is given; "
                               "a phase needs exactly one of them")
        if self.optimize_duration and self.duration_bounds is None:
            raise ProblemError("missing required key: `duration_bounds` is needed "
                               "when optimize_duration = true", path="duration_bounds")
        if self.duration_bounds is not None and self.optimize_duration:
            low, high = self.duration_bounds
            if not 0 < low <= high:
                raise ProblemError(f"need 0 < lower <= upper, got [{low!r}, {high!r}]",
                                   path="duration_bounds")
            if not low <= self.duration <= high:
                raise ProblemError(f"the duration {self.duration!r} is outside "
                                   f"duration_bounds [{low!r}, {high!r}]", path="duration")
        return self


class Solver(_Table):
    """The optimiser and its stopping tests."""

    method: Literal[METHOD_NAMES] = Field("auto", description=(
        'Method: "ddp" (stagewise Newton with feedback rollouts), '
        '"lbfgs" (limited-memory BFGS), "cg" (conjugate gradient), "sd" (steepest '
        'descent), "newton-cg" (truncated Newton), or "auto": "ddp" where it applies, '
        'else "lbfgs".'))
    line_search: Literal[LINE_SEARCH_NAMES] = Field("wolfe", description=(
        'Line search: "wolfe" (strong Wolfe), "armijo" (backtracking) or "brent" (exact).'))
    max_iter: int = Field(1000, ge=0, le=MAX_ITER, strict=True, description=(
        f"Iteration limit (0 to {MAX_ITER:,})."))
    tol: float = Field(1e-10, ge=0, allow_inf_nan=False, strict=True, description=(
        'With stop = "decrease": stop when 0 <= J_k - J_{k+1} < tol (the MPDopt paper\'s test); '
        "0 turns it off and leaves the decision to gtol."))
    gtol: float = Field(1e-8, ge=0, allow_inf_nan=False, strict=True, description=(
        "Stop when the (projected) gradient's infinity norm < gtol (with stop = "
        '"stationary": gtol x max(1, its norm at the start)).'))
    stop: Literal[STOP_NAMES] = Field("stationary", description=(
        '"stationary": converged means first-order stationary (gtol, relative to the start, '
        'or no decrease left above round-off); "decrease": also the paper\'s test on tol.'))
    memory: int = Field(30, ge=1, le=MAX_MEMORY, strict=True, description=(
        f"L-BFGS memory: the number of correction pairs kept (1 to {MAX_MEMORY:,})."))
    backend: Literal[BACKEND_NAMES] = Field("auto", description=(
        'Backend of the forward sweep and the adjoint: "numpy" (reference), '
        '"numba" (compiled per model), "tape" (one interpreter compiled once, no '
        'compilation per model) or "auto": the tape for a model whose numba kernels '
        'are not compiled yet (same iterations and J; mpdopt solve then compiles them '
        'in the background for the next solve), numba once they are, and always for '
        'newton-cg and for the closed loop.'))
    constraint_tol: float = Field(1e-6, gt=0, allow_inf_nan=False, strict=True, description=(
        "The largest violation of a hard constraint accepted at a solution (absolute, "
        "in the constraint's own units)."))
    continuation: list[float] = Field(default_factory=lambda: [1e-4, 1e-2], description=(
        "Penalty continuation: solve first with every point-constraint weight scaled by "
        "these factors (increasing, each in (0, 1)), each solve warm-starting the next, "
        "then with the weights as written; [] for none. max_iter bounds all stages "
        "together; skipped when warm-starting (--init), and, unless written in the "
        "file, by ddp on a linear-quadratic problem (one Newton step is exact there)."))

    @field_validator("continuation")
    @classmethod
    def _increasing_factors(cls, value: list[float]) -> list[float]:
        if any(not (0.0 < f < 1.0) for f in value):
            raise ValueError("each continuation factor must lie in (0, 1)")
        if any(b <= a for a, b in zip(value, value[1:])):
            raise ValueError("continuation factors must increase")
        return value


class Circle(_Table):
    """A circle drawn around a named point of the animation."""

    at: str = Field(strict=True, description="Name of the point at the circle's centre.")
    radius: Expr = Field(description="Radius, an expression of states, parameters and t.")


class Animation(_Table):
    """Named points (two expressions each) and the segments between them."""

    points: dict[str, Annotated[list[Expr], Field(min_length=2, max_length=2)]] = Field(
        min_length=1, description=(
            "Points by name, each [x, y]: two expressions of states, parameters and t."))
    segments: list[tuple[str, str]] = Field(default_factory=list, description=(
        "Pairs of point names joined by a line."))
    circles: list[Circle] = Field(default_factory=list, description="Circles around points.")
    xlim: tuple[Real, Real] | None = Field(None, description=(
        "[xmin, xmax] of the view; default: fitted to the motion."))
    ylim: tuple[Real, Real] | None = Field(None, description=(
        "[ymin, ymax] of the view; default: fitted to the motion."))
    fps: int = Field(20, ge=1, le=MAX_FPS, strict=True, description=(
        f"Frames per second of animation.gif (1 to {MAX_FPS}; at most {MAX_FRAMES:,} "
        "frames in all)."))
    time_label: bool = Field(True, strict=True, description="Write the time on every frame.")
    ground: Real | None = Field(None, description="y of a ground line to draw; default none.")

    @model_validator(mode="after")
    def _names_known(self) -> "Animation":
        names = list(self.points)
        for i, seg in enumerate(self.segments):
            for j, name in enumerate(seg):
                _known(name, names, "point", f"segments[{i}][{j}]")
        for i, circle in enumerate(self.circles):
            _known(circle.at, names, "point", f"circles[{i}].at")
        for key in ("xlim", "ylim"):
            lim = getattr(self, key)
            if lim is not None and not lim[0] < lim[1]:
                raise ProblemError(f"need lower < upper, got [{lim[0]!r}, {lim[1]!r}]", path=key)
        return self


def _animation_tag(value: Any) -> str:
    return "table" if isinstance(value, (dict, Animation)) else "bool"


def _check_animation_flag(value: Any) -> bool:
    if value is True:
        raise ProblemError("`animation = true` needs points to draw; give an "
                           "[output.animation] table with `points` (or set it to false)")
    if value is False:
        return False
    raise ProblemError(f"expected false or an [output.animation] table, got {show_value(value)}")


AnimationSetting = Annotated[
    Annotated[bool, PlainValidator(_check_animation_flag),
              WithJsonSchema({"type": "boolean"}), Tag("bool")]
    | Annotated[Animation, Tag("table")],
    Discriminator(_animation_tag),
]


class Output(_Table):
    """Where the results go and what is drawn."""

    dir: str | None = Field(None, min_length=1, max_length=255, strict=True, description=(
        "Results folder, a relative path below the working folder (no `..`, not "
        "absolute); default results/<name>. `--out` on the command line wins."))
    animation: AnimationSetting = Field(False, description=(
        "false, or a table of points and segments drawn into animation.gif."))

    @field_validator("dir")
    @classmethod
    def _below_working_folder(cls, value: str | None) -> str | None:
        # A file may come from anyone: it names a folder below the working
        # folder only, never one elsewhere (`--out` is the user's own choice).
        if value is None:
            return value
        if any(ord(c) < 32 or ord(c) == 127 for c in value):
            raise ValueError("must not contain control characters")
        parts = value.replace("\\", "/").split("/")
        if value.startswith(("/", "\\", "~")) or (len(value) > 1 and value[1] == ":"):
            raise ValueError("must be a relative path below the working folder "
                             f"(got {value!r}); use `--out` for a folder elsewhere")
        if ".." in parts:
            raise ValueError(f"must not leave the working folder with '..' (got {value!r})")
        if all(part in ("", ".") for part in parts):
            raise ValueError(f"must name a folder below the working folder (got {value!r})")
        return value


class Problem(_Table):
    """A whole problem file."""

    name: str = Field(pattern=r"^[A-Za-z0-9_-]+$", strict=True, description=(
        "Name of the problem ([A-Za-z0-9_-]+); names the results folder."))
    description: str = Field("", strict=True, description="Free text.")
    states: list[Identifier] = Field(min_length=1, description=(
        "State names, ordered, unique identifiers."))
    controls: list[Identifier] = Field(description=(
        "Control names, ordered, unique identifiers; may be empty only when "
        "some phase optimises its duration."))
    parameters: dict[str, Expr] = Field(default_factory=dict, description=(
        "Named constants; each may use earlier parameters."))
    initial: dict[str, Expr] = Field(description=(
        "Initial value or expression of EVERY state, by name."))
    smoothing: Smoothing | None = Field(None, description=(
        "Control smoothing by state augmentation."))
    phases: list[Phase] = Field(min_length=1, description="The phases, in time order.")
    solver: Solver = Field(default_factory=Solver, description="Optimiser settings.")
    output: Output = Field(default_factory=Output, description="Results folder and animation.")
    horizon: float | None = Field(None, gt=0, allow_inf_nan=False, strict=True, description=(
        "Total time, seconds; when given the phase durations must sum to it."))
    time_weight: float = Field(0.0, ge=0, allow_inf_nan=False, strict=True, description=(
        "Cost per second of the whole horizon (J gains time_weight * sum of durations)."))
    bounds: dict[str, tuple[ExtendedReal, ExtendedReal]] = Field(
        default_factory=dict, description=(
            "Hard box bounds [lower, upper] on controls, by name, in every phase; "
            "inf / -inf for none (.inf / -.inf in YAML)."))
    state_bounds: dict[str, tuple[ExtendedReal, ExtendedReal]] = Field(
        default_factory=dict, description=(
            "Hard box bounds [lower, upper] on states, by name, at every node of every "
            "phase; inf / -inf for none (.inf / -.inf in YAML)."))
    mpc: Mpc | None = Field(None, description="Closed-loop MPC against a simulated plant.")

    _source: str | None = PrivateAttr(None)
    _overrides: list[str] = PrivateAttr(default_factory=list)

    @property
    def overrides(self) -> list[str]:
        """The ``--set KEY=VALUE`` strings applied to the file, in order."""
        return self._overrides

    @overrides.setter
    def overrides(self, value: list[str]) -> None:
        self._overrides = list(value)

    @property
    def source(self) -> str | None:
        """The file the problem was read from, or None."""
        return self._source

    @source.setter
    def source(self, value: str | None) -> None:
        self._source = None if value is None else str(value)

    @property
    def phase_names(self) -> list[str]:
        """Name of every phase: its ``name`` or ``"phase<i>"`` (1-based)."""
        return [p.name if p.name is not None else f"phase{i + 1}"
                for i, p in enumerate(self.phases)]

    @property
    def smoothing_enabled(self) -> bool:
        """True when a ``[smoothing]`` table is given with ``enabled = true``."""
        return self.smoothing is not None and self.smoothing.enabled

    @field_validator("states", "controls")
    @classmethod
    def _identifiers(cls, names: list[str]) -> list[str]:
        for i, name in enumerate(names):
            check_identifier(name, f"[{i}]")
        return names

    @model_validator(mode="after")
    def _cross_checks(self) -> "Problem":
        check_problem(self)
        return self


def _known(name: str, names: list[str], kind: str, path: str) -> None:
    if name not in names:
        raise ProblemError(f"unknown {kind} '{name}'{did_you_mean(name, names)}; "
                           f"known: {', '.join(names) or 'none'}", path=path)


def check_identifier(name: str, path: str) -> None:
    """Raise when a declared name is not an identifier or is reserved."""
    import keyword
    import re
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        raise ProblemError(f"'{name}' is not an identifier: use letters, digits and _, "
                           "not starting with a digit", path=path)
    if name in RESERVED_NAMES or keyword.iskeyword(name):
        raise ProblemError(f"'{name}' is reserved (the time, a constant, a function or a "
                           "Python keyword); choose another name", path=path)


def check_problem(problem: Problem) -> None:
    """Checks across keys of a whole problem; raise ProblemError with the key path."""
    from .matrices import as_matrix
    states, controls = problem.states, problem.controls
    _check_names(problem)
    _check_keys(problem.initial, states, "initial", "state",
                lambda s: f"no initial value for state '{s}'")
    if not controls and not any(p.optimize_duration for p in problem.phases):
        raise ProblemError("at least one control is needed unless some phase has "
                           "optimize_duration = true", path="controls")
    n, m = len(states), len(controls)
    names = problem.phase_names
    for i, phase in enumerate(problem.phases):
        at = f"phases[{i}]"
        if names.index(names[i]) != i:
            raise ProblemError(f"phase name '{names[i]}' is used twice (also by "
                               f"phases[{names.index(names[i])}])", path=f"{at}.name")
        if phase.dynamics is not None:
            _check_keys(phase.dynamics, states, f"{at}.dynamics", "state",
                        lambda s: f"missing required key: no right-hand side for state '{s}'")
        if phase.descriptor is not None:
            _check_descriptor(phase.descriptor, n, f"{at}.descriptor")
        as_matrix(phase.cost.Qx, n, path=f"{at}.cost.Qx", what="one per state")
        as_matrix(phase.cost.Qu, m, path=f"{at}.cost.Qu", what="one per control")
        if phase.reset is not None:
            if i == 0:
                raise ProblemError("a reset needs a previous phase: the first phase starts "
                                   "at [initial]", path=f"{at}.reset")
            for key in phase.reset:
                if key in controls:
                    raise ProblemError(f"'{key}' is a control: a reset sets states only "
                                       "(with smoothing the control states are continuous)",
                                       path=f"{at}.reset.{key}")
            _check_keys(phase.reset, states, f"{at}.reset", "state", None)
    if problem.smoothing is not None:
        sm = problem.smoothing
        _check_keys(sm.initial, controls, "smoothing.initial", "control", None)
        if sm.enabled and not controls:
            raise ProblemError("smoothing needs at least one control", path="smoothing.enabled")
        as_matrix(sm.Qv, m, path="smoothing.Qv", definite=sm.enabled, what="one per control")
    _check_keys(problem.bounds, controls, "bounds", "control", None)
    for name, (low, high) in problem.bounds.items():
        if math.isnan(low) or math.isnan(high) or not low <= high:
            raise ProblemError(f"need lower <= upper, got [{low!r}, {high!r}]",
                               path=f"bounds.{name}")
    _check_keys(problem.state_bounds, states, "state_bounds", "state", None)
    for name, (low, high) in problem.state_bounds.items():
        if math.isnan(low) or math.isnan(high) or not low <= high or low == math.inf \
                or high == -math.inf:
            raise ProblemError(f"need lower <= upper with a feasible value between them, "
                               f"got [{low!r}, {high!r}]", path=f"state_bounds.{name}")
    _check_constraint_names(problem)
    _check_costs(problem)
    if problem.horizon is not None:
        total = math.fsum(p.duration for p in problem.phases)
        if not math.isclose(total, problem.horizon, rel_tol=1e-9, abs_tol=0.0):
            raise ProblemError(f"the phase durations sum to {total!r} s but horizon = "
                               f"{problem.horizon!r} s; they must be equal", path="horizon")


def _check_constraint_names(problem: Problem) -> None:
    """Hard constraints are reported by name: every name once."""
    seen: dict[str, str] = {f"state_bounds.{s}": f"state_bounds.{s}" for s in problem.states}
    for i, (phase, pname) in enumerate(zip(problem.phases, problem.phase_names)):
        for j, pc in enumerate(phase.path_constraints):
            name = pc.name if pc.name is not None else f"{pname}.path{j + 1}"
            path = f"phases[{i}].path_constraints[{j}]"
            if name in seen:
                raise ProblemError(f"the constraint name '{name}' is used twice (also by "
                                   f"{seen[name]}); constraint names must be unique",
                                   path=f"{path}.name")
            seen[name] = path
        pc = phase.point_constraint
        if pc is not None and pc.hard:
            for j in range(len(pc.f)):
                name = f"{pname}.point{j + 1}"
                if name in seen:
                    raise ProblemError(f"the constraint name '{name}' is that of phase "
                                       f"'{pname}''s hard point constraint f[{j}]; choose "
                                       "another", path=f"{seen[name]}.name")
                seen[name] = f"phases[{i}].point_constraint.f[{j}]"


def _check_names(problem: Problem) -> None:
    seen: dict[str, str] = {}
    groups = [("states", problem.states), ("controls", problem.controls),
              ("parameters", list(problem.parameters))]
    for group, names in groups:
        for i, name in enumerate(names):
            path = f"parameters.{name}" if group == "parameters" else f"{group}[{i}]"
            if group == "parameters":
                check_identifier(name, path)
            if name in seen:
                raise ProblemError(f"the name '{name}' is declared twice (also at "
                                   f"{seen[name]}); names must be unique across states, "
                                   "controls and parameters", path=path)
            seen[name] = path


def _check_keys(table: dict[str, Any], names: list[str], path: str, kind: str,
                missing: Any) -> None:
    """Keys of ``table`` must be among ``names`` (and all of them if ``missing``)."""
    for key in table:
        if key not in names:
            raise ProblemError(f"unknown {kind} '{key}'{did_you_mean(key, names)}; the "
                               f"{kind}s are: {', '.join(names) or 'none'}", path=f"{path}.{key}")
    if missing is not None:
        for name in names:
            if name not in table:
                raise ProblemError(missing(name), path=f"{path}.{name}")


def _check_descriptor(desc: Descriptor, n: int, path: str) -> None:
    e = desc.mass_matrix
    if len(e) != n:
        raise ProblemError(f"mass_matrix must be {n} x {n} (one row per state); "
                           f"got {len(e)} row{'' if len(e) == 1 else 's'}",
                           path=f"{path}.mass_matrix")
    for i, row in enumerate(e):
        if len(row) != n:
            raise ProblemError(f"every row of mass_matrix needs {n} entries (one per "
                               f"state); got {len(row)}", path=f"{path}.mass_matrix[{i}]")
    if len(desc.rhs) != n:
        raise ProblemError(f"rhs needs {n} entries (one per state, in order); got "
                           f"{len(desc.rhs)}", path=f"{path}.rhs")


def trajectory_bytes(n: int, m: int, steps: int, phases: int, memory: int) -> int:
    """Bytes of the arrays one solve keeps for ``steps`` RK4 steps in all.

    Per step the sweep keeps the node, the four stage inputs and slopes and
    the stage costs (9n + 4 numbers) and the control gradient (m), in double
    and, for the complex-step products, in complex arithmetic (8 + 16 bytes
    each); the ddp method keeps A (n x n), B (n x m), the feedback gain
    (m x n), the stage Hessian ((n+m+1)^2) and the step (m) in doubles;
    L-BFGS keeps ``memory`` pairs of vectors of the decision's size
    (steps * m + phases).  Temporaries and the results written come on top.
    """
    per_step = 24 * (9 * n + m + 4) + 8 * (n * n + 2 * n * m + (n + m + 1) ** 2 + m)
    return steps * per_step + 16 * memory * (steps * m + phases)


def _check_costs(problem: Problem) -> None:
    """The arrays of the solve must fit MAX_TRAJECTORY_BYTES, the animation MAX_FRAMES."""
    n, m = len(problem.states), len(problem.controls)
    if problem.smoothing_enabled:
        n += m  # the controls become states; the rates are the inputs
    steps = sum(p.steps for p in problem.phases)
    need = trajectory_bytes(n, m, steps, len(problem.phases), problem.solver.memory)
    if need > MAX_TRAJECTORY_BYTES:
        worst = max(range(len(problem.phases)), key=lambda i: problem.phases[i].steps)
        raise ProblemError(
            f"{steps:,} steps in all need about {need / 1024**3:.1f} GiB of arrays for "
            f"{n} states and {m} controls; at most {MAX_TRAJECTORY_BYTES / 1024**3:g} GiB "
            "is allowed", path=f"phases[{worst}].steps",
            hint="use fewer steps (or a smaller solver.memory)")
    anim = problem.output.animation
    if isinstance(anim, Animation):
        horizon = math.fsum(p.duration_bounds[1] if p.optimize_duration and p.duration_bounds
                            else p.duration for p in problem.phases)
        frames = horizon * anim.fps
        if not frames <= MAX_FRAMES:
            raise ProblemError(
                f"{anim.fps} frames per second over a horizon of up to {horizon:g} s make "
                f"{frames:,.0f} frames; at most {MAX_FRAMES:,} are drawn",
                path="output.animation.fps", hint="lower fps")
