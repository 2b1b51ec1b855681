"""A seeded structural fuzz of the example files: bad input is a message, never a traceback.

Each example in ``problems/`` is mutated at random (a key dropped, a value of
another type, an extreme number, a hostile name or string) and written back
as YAML (the same keys as TOML).  Every mutation must either load or raise
one :class:`ProblemError`; a subset is solved end to end (numpy backend, a
few iterations, figures drawn), where the exit code must be 0, 1 or 2 and
nothing else may escape.  The seed is fixed, so a failure here reproduces;
``MPDOPT_FUZZ_SEED`` and ``MPDOPT_FUZZ_COUNT`` widen the search locally.
"""

from __future__ import annotations

import copy
import math
import os
import random
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

from mpdopt_cli.commands.solve import run_solve
from mpdopt_cli.errors import MpdoptError, ProblemError
from mpdopt_cli.spec import load_problem

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "problems").glob("*.toml"))
SEED = int(os.environ.get("MPDOPT_FUZZ_SEED", "20261215"))
COUNT = int(os.environ.get("MPDOPT_FUZZ_COUNT", "25"))

EXTREME_NUMBERS = [0, -1, 1e308, -1e308, 1e-308, 2 ** 63, -(2 ** 63), 10 ** 30, math.inf,
                   -math.inf, math.nan, 3.5, True]
HOSTILE_STRINGS = ["", " ", "[/x]", "[bold red]x[/]", "\x1b]0;pwned\x07\x1b[2J", "$\\frac{$",
                   "x" * 10_000, "../../victim", "/etc", "__import__('os').system('true')",
                   "1/0", "sqrt(-1)", "x**(10**300)", "é∂ƒ", "a\x00b", "nan", "inf", "1e999",
                   "{", "phase1"]
OTHER_TYPES = [[], {}, [1, 2], {"a": 1}, "text", 1, 1.5, None, [["1", "0"], ["0"]]]


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path of a nested dict/list document, the root excluded."""
    found = []
    if isinstance(node, dict):
        items = node.items()
    elif isinstance(node, list):
        items = enumerate(node)
    else:
        return found
    for key, value in items:
        found.append(prefix + (key,))
        found.extend(_paths(value, prefix + (key,)))
    return found


def _get(doc: Any, path: tuple) -> Any:
    for key in path:
        doc = doc[key]
    return doc


def mutate(doc: dict, rng: random.Random) -> tuple[dict, str]:
    """One random structural change of ``doc``; the change described."""
    doc = copy.deepcopy(doc)
    path = rng.choice(_paths(doc))
    parent, key = _get(doc, path[:-1]), path[-1]
    value = parent[key]
    kind = rng.choice(["drop", "type", "number", "string", "duplicate"])
    if kind == "drop":
        del parent[key]
        return doc, f"drop {path}"
    if kind == "number" or (kind == "type" and isinstance(value, str)):
        new = rng.choice(EXTREME_NUMBERS)
    elif kind == "string":
        new = rng.choice(HOSTILE_STRINGS)
    elif kind == "duplicate" and isinstance(parent, list):
        parent.insert(key, copy.deepcopy(value))
        return doc, f"duplicate {path}"
    else:
        new = rng.choice(OTHER_TYPES)
    parent[key] = new
    return doc, f"set {path} = {new!r:.60}"


def _cases() -> list[tuple[Path, int]]:
    return [(path, i) for path in EXAMPLES for i in range(COUNT)]


def _mutant(path: Path, i: int, tmp_path: Path) -> tuple[Path, str]:
    rng = random.Random(f"{SEED}:{path.stem}:{i}")
    doc = tomllib.loads(path.read_text())
    mutated, change = mutate(doc, rng)
    target = tmp_path / f"{path.stem}.yaml"
    target.write_text(yaml.safe_dump(mutated, allow_unicode=True))
    return target, change


def test_the_fuzz_covers_every_example():
    assert len(EXAMPLES) >= 8
    # The mutations differ: the seed reaches many key paths of each file.
    changes = {mutate(tomllib.loads(EXAMPLES[0].read_text()),
                      random.Random(f"{SEED}:x:{i}"))[1] for i in range(COUNT)}
    assert len(changes) > COUNT // 2


@pytest.mark.parametrize("path, i", _cases(), ids=lambda v: v.stem if isinstance(v, Path)
                         else str(v))
def test_a_mutated_example_loads_or_is_one_problem_error(path, i, tmp_path):
    target, change = _mutant(path, i, tmp_path)
    try:
        load_problem(target)
    except ProblemError as exc:
        message = str(exc)
        assert message.strip(), change
        assert str(target) in message or "`" in message, (change, message)
    except Exception as exc:  # noqa: BLE001 - the point is to see what escapes
        pytest.fail(f"{change}: {type(exc).__name__} escaped: {exc}")


# The end-to-end subset: the small examples, each mutation solved for a few iterations.
SMALL = ["lq-double-integrator", "switched-two-phase", "min-time-double-integrator"]
SOLVED = [(ROOT / "problems" / f"{name}.toml", i) for name in SMALL for i in range(3)]


@pytest.mark.slow
@pytest.mark.parametrize("path, i", SOLVED, ids=lambda v: v.stem if isinstance(v, Path)
                         else str(v))
def test_a_mutated_example_solves_fails_or_is_bad_input(path, i, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    target, change = _mutant(path, i, tmp_path)
    # L-BFGS on the numpy backend: no compiled kernels to build for each new model.
    overrides = ["solver.max_iter=3", 'solver.method="lbfgs"']
    try:
        problem = load_problem(target)
    except ProblemError:
        return  # covered by the test above
    if any(ph.steps > 400 for ph in problem.phases):
        overrides += [f"phases[{k}].steps=50" for k in range(len(problem.phases))]
    try:
        code = run_solve(target, out=tmp_path / "res", overrides=overrides,
                         backend="numpy", quiet=False)
    except MpdoptError:
        return  # one message and exit 1 or 2 at the error boundary
    except Exception as exc:  # noqa: BLE001
        pytest.fail(f"{change}: {type(exc).__name__} escaped: {exc}")
    assert code in (0, 1), change
    assert (tmp_path / "res" / "summary.json").exists(), change
    assert (tmp_path / "res" / "trajectory.csv").exists(), change
