"""The work of ``mpdopt batch PATH... --out DIR``: solve many problems, or one over a grid.

Every problem file given, or found in the folders given, is solved into its
own results folder ``DIR/<name>``; ``--sweep KEY=V1,V2`` solves one file once
per combination of values.  The outcome of every run goes to ``DIR/batch.csv``
and ``DIR/batch.json`` and, with ``--junit``, to a JUnit XML file for CI.

Every output path is checked before the first run (bad input, exit 2): the
tables and the JUnit report are written only after all the runs, and a
batch must not lose them then.  Run folders are never named like the tables
or the report.  ``--timeout SECONDS`` limits each run (see
:mod:`~mpdopt_cli.commands.batch_runner` for what it means in each mode); a
run past it is a failed run, "timed out after N s".

Exit code: 130 when interrupted, else 2 when any run was bad input, else 1
when any run failed, did not converge or crashed, else 0.  The command and
its options are in :mod:`.batch`, which imports this module when the command
runs.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import time
import uuid
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..console import (EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, err,
                       printable)
from ..choices import BACKEND_NAMES, METHOD_NAMES, check_choice
from ..errors import MpdoptError, ProblemError
from ..spec.overrides import parse_key, parse_value
from .batch_runner import (STATUSES, RunOptions, RunSpec, default_jobs, import_dask,
                           run_dask, run_local, run_lockstep)

SUFFIXES = (".toml", ".yaml", ".yml")
#: Characters kept in a run's folder name; any other run of characters becomes "_".
_UNSAFE = re.compile(r"[^A-Za-z0-9._=+-]+")
_MAX_NAME = 120
#: Names Windows reserves for devices, whatever the extension.
_DEVICES = {"con", "prn", "aux", "nul", *(f"com{k}" for k in range(1, 10)),
            *(f"lpt{k}" for k in range(1, 10))}
TABLE_NAMES = ("batch.csv", "batch.json")
#: Characters XML 1.0 cannot hold, even escaped (C0 controls but tab, line
#: feed and carriage return; surrogates; U+FFFE and U+FFFF).
_NOT_XML = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ud800-\udfff\ufffe\uffff]")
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
    if name.split(".")[0].lower() in _DEVICES:
        name = f"{name}_"
    if len(name) > _MAX_NAME:
        digest = hashlib.sha1(text.encode()).hexdigest()[:10]
        name = f"{name[:_MAX_NAME - 11]}-{digest}"
    return name


def plan_runs(files: Sequence[Path], out: Path, overrides: Sequence[str] = (),
              sweeps: Sequence[tuple[str, list[str]]] = (),
              reserved: Sequence[str] = TABLE_NAMES) -> list[RunSpec]:
    """One :class:`RunSpec` per file, or per combination of swept values.

    A run is named by the file's stem, with sweeps followed by
    ``__KEY=VALUE`` for each swept key (made safe); names that clash with
    each other or with a ``reserved`` name (the tables, the JUnit report
    when it goes into ``out``) get ``-2``, ``-3``, ...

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
    runs, taken = [], {name.lower() for name in reserved}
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
    """``out/batch.csv`` (one column per swept key) and ``out/batch.json``.

    Each is written whole through a temporary file, so an old table is
    replaced only by a complete new one.
    """
    out.mkdir(parents=True, exist_ok=True)
    buffer = io.StringIO(newline="")
    writer = csv.writer(buffer)
    writer.writerow([*COLUMNS, *sweep_keys])
    for r in records:
        writer.writerow([_cell(r[c]) for c in COLUMNS]
                        + [r["sweep"].get(k, "") for k in sweep_keys])
    doc = {"runs": [{**r, "sweep": {k: parse_value(v) for k, v in r["sweep"].items()}}
                    for r in records],
           "counts": {s: sum(r["status"] == s for r in records) for s in STATUSES},
           "exit_code": batch_exit_code(records), "wall_time_s": wall_time_s}
    _write_whole(out / "batch.csv", buffer.getvalue().encode("utf-8"))
    _write_whole(out / "batch.json",
                 (json.dumps(doc, indent=2, default=str) + "\n").encode("utf-8"))


def _write_whole(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def check_outputs(out: Path, junit: Path | None) -> list[str]:
    """Check, before any run, that the tables and the report can be written.

    Nothing is created: a batch stopped by bad input leaves no folder behind.

    Returns
    -------
    list of str
        The names no run folder may take: the tables and, when the JUnit
        report goes into ``out`` or a folder below it, the first part of its
        path there.

    Raises
    ------
    ProblemError
        ``path="--out"`` or ``"--junit"``: a file where a folder is needed or
        the reverse, a folder that cannot be created or written, a report
        that would overwrite a table.
    """
    _writable_folder(out, "--out")
    for name in TABLE_NAMES:
        if (out / name).is_dir():
            raise ProblemError(f"'{out / name}' is a folder; the batch writes its table "
                               "there", path="--out", hint="remove it or choose another --out")
    reserved = list(TABLE_NAMES)
    if junit is None:
        return reserved
    if junit.is_dir():
        raise ProblemError(f"'{junit}' is a folder; --junit names the report file",
                           path="--junit", hint=f"for example --junit {junit / 'junit.xml'}")
    if junit.exists() and not os.access(junit, os.W_OK):
        raise ProblemError(f"cannot write '{junit}' (permission denied)", path="--junit")
    _writable_folder(junit.parent, "--junit")
    try:
        inside = junit.resolve().relative_to(out.resolve()).parts
    except ValueError:
        inside = ()
    if len(inside) == 1 and inside[0].lower() in TABLE_NAMES:
        raise ProblemError(f"'{junit}' is the batch's own table", path="--junit",
                           hint="name another file, for example junit.xml")
    if inside:
        reserved.append(inside[0])
    return reserved


def _writable_folder(folder: Path, option: str) -> None:
    """``folder`` is a writable folder, or can be made one (nothing is created)."""
    if folder.exists() and not folder.is_dir():
        raise ProblemError(f"'{folder}' exists and is not a folder", path=option)
    existing = folder.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ProblemError(f"cannot create the folder '{folder}': '{existing}' is a file",
                           path=option)
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ProblemError(f"cannot write into '{existing}' (permission denied)", path=option)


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

    def text(value: Any) -> str:
        # Names, paths and messages come from files: XML 1.0 cannot hold
        # every character they may have, so those it cannot are made visible.
        return _NOT_XML.sub(lambda m: f"\\x{ord(m.group()):02x}" if ord(m.group()) < 0x100
                            else f"\\u{ord(m.group()):04x}", str(value))

    attrs = {"name": "mpdopt", "tests": str(len(records)), "failures": count(_FAILURES),
             "errors": count(_ERRORS), "skipped": count(("interrupted",)),
             "time": f"{wall_time_s:.3f}"}
    root = ET.Element("testsuites", attrs)
    suite = ET.SubElement(root, "testsuite", {
        **attrs, "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S")})
    for r in records:
        case = ET.SubElement(suite, "testcase", {
            "classname": text(f"mpdopt.{Path(r['file']).stem}"), "name": text(r["name"]),
            "time": f"{r['wall_time_s']:.3f}", "file": text(r["file"])})
        status = "" if r["message"].startswith(r["status"]) else f"{r['status']}: "
        message = text(r["message"])
        detail = text(f"{status}{r['message']}\nresults: {r['folder']}")
        if r["status"] in _FAILURES:
            ET.SubElement(case, "failure", {"message": message,
                                            "type": r["status"]}).text = detail
        elif r["status"] in _ERRORS:
            ET.SubElement(case, "error", {"message": message,
                                          "type": r["status"]}).text = detail
        elif r["status"] == "interrupted":
            ET.SubElement(case, "skipped", {"message": message})
        ET.SubElement(case, "system-out").text = (
            f"cost = {_cell(r['cost'])}, iterations = {_cell(r['iterations'])}\n{detail}")
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    ET.ElementTree(root).write(buffer, encoding="utf-8", xml_declaration=True)
    _write_whole(path, buffer.getvalue())


def progress_line(record: dict[str, Any], done: int, total: int) -> str:
    """One line per finished run: status, name, cost, iterations, seconds."""
    cost = "" if record["cost"] is None else f"J = {record['cost']:.6e}"
    nit = "" if record["iterations"] is None else f"{record['iterations']} it"
    line = (f"[{done}/{total}] {record['status']:<13} {record['name']}  {cost:<16} "
            f"{nit:>8}  {record['wall_time_s']:6.2f} s")
    if record["status"] not in ("converged", "not-converged") and record["message"]:
        line += "  " + record["message"].splitlines()[0]
    return printable(line)


def run_batch(paths: Sequence[Path], *, out: Path, jobs: int | None = None,
              junit: Path | None = None, sweeps: Sequence[str] = (),
              overrides: Sequence[str] = (), method: str | None = None,
              max_iter: int | None = None, backend: str | None = None,
              figures: bool = True, dask: str | None = None, quiet: bool = False,
              timeout: float | None = None) -> int:
    """Everything ``mpdopt batch`` does; returns the exit code.

    Raises
    ------
    ProblemError
        Before any run: no problem files, an unknown ``--method`` or
        ``--backend``, a bad ``--sweep``, ``--jobs`` below
        1, ``--sweep`` with several files, ``--dask`` without Dask or with
        ``--timeout``, a ``--timeout`` that is not a positive number, an
        output path that cannot be written (:func:`check_outputs`).
    MpdoptError
        When the tables or the report cannot be written after the runs after
        all (a full disk): the message names what was lost.
    """
    t0 = time.perf_counter()
    if jobs is not None and jobs < 1:
        raise ProblemError(f"must be at least 1, got {jobs}", path="--jobs")
    if timeout is not None and not (math.isfinite(timeout) and timeout > 0):
        raise ProblemError(f"expected a positive number of seconds, got {timeout:g}",
                           path="--timeout")
    if timeout is not None and dask is not None:
        raise ProblemError("is not available with --dask: a run on a cluster worker "
                           "cannot be stopped from here", path="--timeout",
                           hint="use the cluster's own limits, or run locally")
    if method is not None:
        check_choice(method, METHOD_NAMES, "--method")
    if backend is not None:
        check_choice(backend, BACKEND_NAMES, "--backend")
    for item in overrides:
        if "=" not in item:
            raise ProblemError(f"expected KEY=VALUE, got '{item}'", file="--set")
    grid = parse_sweeps(sweeps)
    files = collect_files(paths)
    if dask is not None:
        import_dask()  # fail before anything runs
    reserved = check_outputs(Path(out), None if junit is None else Path(junit))
    specs = plan_runs(files, Path(out), overrides, grid, reserved=reserved)
    options = RunOptions(method=method, max_iter=max_iter, backend=backend, figures=figures,
                         timeout=timeout)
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
    try:
        write_tables(records, Path(out), [key for key, _ in grid], wall_time_s=wall)
        if junit is not None:
            write_junit(records, Path(junit), wall_time_s=wall)
    except OSError as exc:
        # The paths were checked before the runs; what fails now (a full
        # disk, a folder removed meanwhile) is reported with the outcomes,
        # which would otherwise be lost.
        lost = "\n".join(progress_line(r, k + 1, len(records)) for k, r in enumerate(records))
        raise MpdoptError(f"cannot write the batch's tables: {exc}\n{lost}") from exc
    if not quiet:
        counts = ", ".join(f"{sum(r['status'] == s for r in records)} {s}" for s in STATUSES
                           if any(r["status"] == s for r in records))
        err.print(printable(f"{len(records)} runs in {wall:.1f} s: {counts}; "
                            f"table in {Path(out) / 'batch.csv'}"), markup=False,
                  highlight=False)
    return batch_exit_code(records)

