"""``mpdopt batch PATH... --out DIR``: solve many problems, or one over a grid.

Every problem file given, or found in the folders given, is solved into its
own results folder ``DIR/<name>``; ``--sweep KEY=V1,V2`` solves one file once
per combination of values.  The outcome of every run goes to ``DIR/batch.csv``
and ``DIR/batch.json`` and, with ``--junit``, to a JUnit XML file for CI.

Exit code: 130 when interrupted, else 2 when any run was bad input, else 1
when any run failed, did not converge or crashed, else 0.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import re
import time
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import typer

from ..console import (EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, err,
                       error_boundary)
from ..errors import ProblemError
from ..spec.overrides import parse_key, parse_value
from .batch_runner import (STATUSES, RunOptions, RunSpec, default_jobs, import_dask,
                           run_dask, run_local, run_lockstep)

SUFFIXES = (".toml", ".yaml", ".yml")
#: Characters kept in a run's folder name; any other run of characters becomes "_".
_UNSAFE = re.compile(r"[^A-Za-z0-9._=+-]+")
_MAX_NAME = 120
_FAILURES = ("not-converged", "failed")
_ERRORS = ("bad-input", "error")
COLUMNS = ("file", "name", "status", "cost", "iterations", "wall_time_s", "folder",
           "message")


def collect_files(paths: Sequence[Path]) -> list[Path]:
    """The problem files named, folders expanded to their sorted problem files.

    Raises
    ------
    ProblemError
        When a path does not exist, or no problem file is found at all.
    """
    files: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():
            files.extend(sorted(p for p in path.iterdir()
                                if p.suffix in SUFFIXES and p.is_file()))
        elif path.exists():
            files.append(path)
        else:
            raise ProblemError("no such file or folder", file=path)
    unique, seen = [], set()
    for path in files:
        if path.resolve() not in seen:
            seen.add(path.resolve())
            unique.append(path)
    if not unique:
        raise ProblemError("no problem files (*.toml, *.yaml, *.yml) found in "
                           + ", ".join(f"'{p}'" for p in paths))
    return unique


def split_values(text: str) -> list[str]:
    """Split ``V1,V2,...`` on the commas outside brackets, braces and quotes.

    ``"[0, 1],[1, 0]"`` gives ``["[0, 1]", "[1, 0]"]``.
    """
    parts, depth, quote, start = [], 0, "", 0
    for k, char in enumerate(text):
        if quote:
            quote = "" if char == quote else quote
        elif char in "\"'":
            quote = char
        elif char in "[{(":
            depth += 1
        elif char in "]})":
            depth -= 1
        elif char == "," and depth == 0:
            parts.append(text[start:k].strip())
            start = k + 1
    parts.append(text[start:].strip())
    return parts


def parse_sweeps(items: Sequence[str]) -> list[tuple[str, list[str]]]:
    """Read every ``--sweep KEY=V1,V2,...`` into ``(KEY, [V1, V2, ...])``.

    Raises
    ------
    ProblemError
        ``path="--sweep"`` for a missing ``=``, an empty value, a key path
        that is not written like ``phases[0].steps``, or a key swept twice.
    """
    sweeps: list[tuple[str, list[str]]] = []
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ProblemError(f"expected KEY=V1,V2,..., got '{item}'", path="--sweep")
        try:
            parse_key(key)
        except ProblemError as exc:
            raise ProblemError(exc.message, file="--sweep", path=key) from exc
        values = split_values(text)
        if any(not v for v in values):
            raise ProblemError(f"an empty value in '{text}'; separate values with ','",
                               file="--sweep", path=key)
        if key in (k for k, _ in sweeps):
            raise ProblemError("swept twice; give all its values in one --sweep",
                               file="--sweep", path=key)
        sweeps.append((key, values))
    return sweeps


def safe_name(text: str) -> str:
    """``text`` made safe as a folder name on every system."""
    name = _UNSAFE.sub("_", text).strip("._") or "run"
    if len(name) > _MAX_NAME:
        digest = hashlib.sha1(text.encode()).hexdigest()[:10]
        name = f"{name[:_MAX_NAME - 11]}-{digest}"
    return name


def plan_runs(files: Sequence[Path], out: Path, overrides: Sequence[str] = (),
              sweeps: Sequence[tuple[str, list[str]]] = ()) -> list[RunSpec]:
    """One :class:`RunSpec` per file, or per combination of swept values.

    A run is named by the file's stem, with sweeps followed by
    ``__KEY=VALUE`` for each swept key (made safe); names that clash get
    ``-2``, ``-3``, ...

    Raises
    ------
    ProblemError
        When sweeps are given with more than one file.
    """
    if sweeps and len(files) != 1:
        raise ProblemError(f"--sweep runs one problem file over a grid; {len(files)} "
                           "were given", path="--sweep",
                           hint="run one batch per file, or drop --sweep")
    grid = list(itertools.product(*(values for _, values in sweeps))) if sweeps else [()]
    keys = [key for key, _ in sweeps]
    runs, taken = [], set()
    for file in files:
        for combo in grid:
            sweep = dict(zip(keys, combo))
            base = name = safe_name("__".join([file.stem]
                                              + [f"{k}={v}" for k, v in sweep.items()]))
            n = 1
            while name.lower() in taken:  # case-insensitive file systems too
                n += 1
                name = f"{base}-{n}"
            taken.add(name.lower())
            folder = out / name
            runs.append(RunSpec(
                file=str(file), name=name, folder=str(folder), path=str(file.resolve()),
                folder_abs=str(folder.resolve()),
                overrides=tuple(overrides) + tuple(f"{k}={v}" for k, v in sweep.items()),
                sweep=sweep))
    return runs


def batch_exit_code(records: Sequence[dict[str, Any]]) -> int:
    """130 interrupted, else 2 bad input, else 1 any failure, else 0."""
    statuses = {r["status"] for r in records}
    if "interrupted" in statuses:
        return EXIT_INTERRUPTED
    if "bad-input" in statuses:
        return EXIT_BAD_INPUT
    if statuses & {"not-converged", "failed", "error"}:
        return EXIT_FAILED
    return EXIT_OK


def write_tables(records: Sequence[dict[str, Any]], out: Path, sweep_keys: Sequence[str],
                 *, wall_time_s: float) -> None:
    """``out/batch.csv`` (one column per swept key) and ``out/batch.json``."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "batch.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([*COLUMNS, *sweep_keys])
        for r in records:
            writer.writerow([_cell(r[c]) for c in COLUMNS]
                            + [r["sweep"].get(k, "") for k in sweep_keys])
    doc = {"runs": [{**r, "sweep": {k: parse_value(v) for k, v in r["sweep"].items()}}
                    for r in records],
           "counts": {s: sum(r["status"] == s for r in records) for s in STATUSES},
           "exit_code": batch_exit_code(records), "wall_time_s": wall_time_s}
    (out / "batch.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")


def _cell(value: Any) -> str:
    if value is None:
        return ""
    return repr(value) if isinstance(value, float) else str(value)


def write_junit(records: Sequence[dict[str, Any]], path: Path, *,
                wall_time_s: float) -> None:
    """A JUnit XML report: one ``<testcase>`` per run in one ``<testsuite>``.

    A run that failed or did not converge is a ``<failure>``; bad input or a
    crash an ``<error>``; an interrupted run is ``<skipped>``.
    """
    def count(statuses: tuple[str, ...]) -> str:
        return str(sum(r["status"] in statuses for r in records))

    attrs = {"name": "mpdopt", "tests": str(len(records)), "failures": count(_FAILURES),
             "errors": count(_ERRORS), "skipped": count(("interrupted",)),
             "time": f"{wall_time_s:.3f}"}
    root = ET.Element("testsuites", attrs)
    suite = ET.SubElement(root, "testsuite", {
        **attrs, "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S")})
    for r in records:
        case = ET.SubElement(suite, "testcase", {
            "classname": f"mpdopt.{Path(r['file']).stem}", "name": r["name"],
            "time": f"{r['wall_time_s']:.3f}", "file": r["file"]})
        status = "" if r["message"].startswith(r["status"]) else f"{r['status']}: "
        detail = f"{status}{r['message']}\nresults: {r['folder']}"
        if r["status"] in _FAILURES:
            ET.SubElement(case, "failure", {"message": r["message"],
                                            "type": r["status"]}).text = detail
        elif r["status"] in _ERRORS:
            ET.SubElement(case, "error", {"message": r["message"],
                                          "type": r["status"]}).text = detail
        elif r["status"] == "interrupted":
            ET.SubElement(case, "skipped", {"message": r["message"]})
        ET.SubElement(case, "system-out").text = (
            f"cost = {_cell(r['cost'])}, iterations = {_cell(r['iterations'])}\n{detail}")
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


def progress_line(record: dict[str, Any], done: int, total: int) -> str:
    """One line per finished run: status, name, cost, iterations, seconds."""
    cost = "" if record["cost"] is None else f"J = {record['cost']:.6e}"
    nit = "" if record["iterations"] is None else f"{record['iterations']} it"
    line = (f"[{done}/{total}] {record['status']:<13} {record['name']}  {cost:<16} "
            f"{nit:>8}  {record['wall_time_s']:6.2f} s")
    if record["status"] not in ("converged", "not-converged") and record["message"]:
        line += "  " + record["message"].splitlines()[0]
    return line


def run_batch(paths: Sequence[Path], *, out: Path, jobs: int | None = None,
              junit: Path | None = None, sweeps: Sequence[str] = (),
              overrides: Sequence[str] = (), method: str | None = None,
              max_iter: int | None = None, backend: str | None = None,
              figures: bool = True, dask: str | None = None, quiet: bool = False) -> int:
    """Everything ``mpdopt batch`` does; returns the exit code.

    Raises
    ------
    ProblemError
        Before any run: no problem files, a bad ``--sweep``, ``--jobs`` below
        1, ``--sweep`` with several files, ``--dask`` without Dask.
    """
    t0 = time.perf_counter()
    if jobs is not None and jobs < 1:
        raise ProblemError(f"must be at least 1, got {jobs}", path="--jobs")
    for item in overrides:
        if "=" not in item:
            raise ProblemError(f"expected KEY=VALUE, got '{item}'", file="--set")
    grid = parse_sweeps(sweeps)
    specs = plan_runs(collect_files(paths), Path(out), overrides, grid)
    if dask is not None:
        import_dask()  # fail before anything runs
    options = RunOptions(method=method, max_iter=max_iter, backend=backend, figures=figures)
    done = 0

    def on_done(record: dict[str, Any]) -> None:
        nonlocal done
        done += 1
        if not quiet:
            err.print(progress_line(record, done, len(specs)), markup=False,
                      highlight=False)

    if dask is not None:
        records = run_dask(specs, options, dask, on_done)
    elif backend == "numpy":
        records = run_lockstep(specs, options, on_done)
    else:
        records = run_local(specs, options, jobs or default_jobs(), on_done)
    wall = time.perf_counter() - t0
    write_tables(records, Path(out), [key for key, _ in grid], wall_time_s=wall)
    if junit is not None:
        write_junit(records, Path(junit), wall_time_s=wall)
    if not quiet:
        counts = ", ".join(f"{sum(r['status'] == s for r in records)} {s}" for s in STATUSES
                           if any(r["status"] == s for r in records))
        err.print(f"{len(records)} runs in {wall:.1f} s: {counts}; "
                  f"table in {Path(out) / 'batch.csv'}", markup=False, highlight=False)
    return batch_exit_code(records)


def batch_command(paths: list[Path], out: Path, jobs: int | None, junit: Path | None,
                  sweeps: list[str], overrides: list[str], method: str | None,
                  max_iter: int | None, backend: str | None, figures: bool,
                  dask: str | None, quiet: bool) -> None:
    with error_boundary():
        code = run_batch(paths, out=out, jobs=jobs, junit=junit, sweeps=sweeps,
                         overrides=overrides, method=method, max_iter=max_iter,
                         backend=backend, figures=figures, dask=dask, quiet=quiet)
    raise typer.Exit(code)
