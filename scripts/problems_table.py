"""Write the measured-results table of ``problems/README.md``.

Solves every ``problems/*.toml`` with the installed ``mpdopt`` command at the
file's own settings and writes one row per file between the
``<!-- results:start -->`` and ``<!-- results:end -->`` markers of
``problems/README.md``.  The method, J, iterations and converged columns are
deterministic: ``tests/problems/test_problems_table.py`` checks them against
fresh solves of the examples, so a change of the solver that moves an
example's result fails the tests until the table is regenerated.  The time
columns are measurements of the run that wrote the table.

Run from anywhere::

    .venv/bin/python scripts/problems_table.py           # solve all, write the table
    .venv/bin/python scripts/problems_table.py --check   # solve all, compare only

``scripts/gallery.py`` writes the same table (with this module's code) while
it copies the figures.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ROOT / "problems"
PROBLEMS_README = PROBLEMS / "README.md"
START, END = "<!-- results:start -->", "<!-- results:end -->"

#: Significant digits of J in the table.
J_DIGITS = 8
#: Relative tolerance of the check of J against a fresh solve: the table's
#: rounding is at most half a unit of its last digit (5e-8 relative), a
#: change of the solver's result is far larger.
J_RTOL = 1e-7
#: The table's header.
HEADER = ("| file | what it shows | J | iterations | method | wall time (s) | solve (s) "
          "| converged |")


@dataclass(frozen=True)
class Outcome:
    """What one solve measured.

    Attributes
    ----------
    stem : str
        The problem file's name without ``.toml``.
    cost : float or None
        The final cost J; None when the solve failed.
    iterations : int or None
        Optimiser iterations.
    converged : bool
        Whether the optimiser reported convergence.
    wall_s : float or None
        Wall time of the whole command as ``summary.json`` gives it, s
        (loading, compiling or loading the cached backend, solving, writing).
    solve_s : float or None
        The optimisation alone, s.
    message : str
        The optimiser's message, or the error of a failed run.
    method : str
        The method that ran ("auto" resolved).
    """

    stem: str
    cost: float | None
    iterations: int | None
    converged: bool
    wall_s: float | None
    solve_s: float | None
    message: str
    method: str = ""


def outcome_of(stem: str, summary: dict) -> Outcome:
    """The outcome of a solve from its ``summary.json``.

    Parameters
    ----------
    stem : str
        The problem file's name without ``.toml``.
    summary : dict
        The parsed ``summary.json`` (section 3 of the contract).

    Returns
    -------
    Outcome
    """
    timings = summary.get("timings", {})
    return Outcome(stem=stem, cost=float(summary["cost"]),
                   iterations=int(summary["iterations"]),
                   converged=bool(summary["converged"]),
                   wall_s=float(summary["wall_time_s"]),
                   solve_s=float(timings.get("solve_s", math.nan)),
                   message=str(summary.get("message", "")),
                   method=str(summary.get("method", "")))


def mpdopt_command() -> list[str]:
    """Return the command that runs the installed ``mpdopt`` CLI.

    Returns
    -------
    list of str
        The ``mpdopt`` next to this interpreter, else the repository's
        ``.venv``, else the one on ``PATH``.
    """
    for candidate in (
        Path(sys.executable).with_name("mpdopt"),
        ROOT / ".venv" / "bin" / "mpdopt",
    ):
        if candidate.is_file():
            return [str(candidate)]
    found = shutil.which("mpdopt")
    if found is None:
        raise SystemExit("`mpdopt` not found: install the package (make install)")
    return [found]


def solve(command: list[str], path: Path, out: Path) -> Outcome:
    """Solve one problem file into the results folder ``out``.

    Parameters
    ----------
    command : list of str
        The ``mpdopt`` command.
    path : Path
        The problem file.
    out : Path
        The results folder to write (must not exist, or be one mpdopt wrote).

    Returns
    -------
    Outcome
        The measured results (cost None when the command failed).
    """
    proc = subprocess.run(
        [*command, "solve", str(path), "--out", str(out), "--quiet", "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=False,
    )
    try:
        summary = json.loads(proc.stdout)
    except json.JSONDecodeError:
        summary = {}
    if proc.returncode != 0 or "cost" not in summary:
        message = summary.get("message") or " ".join(proc.stderr.strip().splitlines()[-1:])
        return Outcome(path.stem, None, None, False, None, None, str(message))
    return outcome_of(path.stem, summary)


def describe(readme: str) -> dict[str, str]:
    """Read the "what it shows" column of the descriptive table.

    Parameters
    ----------
    readme : str
        The text of ``problems/README.md``.

    Returns
    -------
    dict
        Problem stem to its description, for every row of the form
        ``| `stem.toml` | what it shows | source |`` outside the markers.
    """
    rows = re.findall(r"^\|\s*`([^`]+)\.toml`\s*\|\s*([^|]+?)\s*\|", _outside(readme), re.M)
    return dict(rows)


def header_line(path: Path) -> str:
    """Return the first comment line of a problem file (its title)."""
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def format_cost(cost: float) -> str:
    """J as the table prints it (:data:`J_DIGITS` significant digits)."""
    return f"{cost:.{J_DIGITS}g}"


def table(outcomes: list[Outcome], descriptions: dict[str, str]) -> str:
    """Format the measured results as a markdown table.

    Parameters
    ----------
    outcomes : list of Outcome
        One per problem file.
    descriptions : dict
        Problem stem to "what it shows".

    Returns
    -------
    str
        The table, with a header row, and a line on where it was measured.
    """
    lines = [HEADER, "|---|---|---:|---:|---|---:|---:|---|"]
    for o in outcomes:
        what = descriptions.get(o.stem, "")
        if o.cost is None:
            message = o.message.replace("|", "/")  # one cell
            lines.append(f"| `{o.stem}.toml` | {what} | failed: {message} | | | | | no |")
            continue
        lines.append(
            f"| `{o.stem}.toml` | {what} | {format_cost(o.cost)} | {o.iterations} "
            f"| {o.method} | {o.wall_s:.1f} | {o.solve_s:.4f} "
            f"| {'yes' if o.converged else 'no'} |"
        )
    when = datetime.date.today().isoformat()
    lines += [
        "",
        f"J to {J_DIGITS} significant digits. Method, J, iterations and converged are "
        "checked against fresh solves by `tests/problems/test_problems_table.py`; the "
        f"times are of one run on {when}, {os.cpu_count()} cores, "
        f"{platform.python_implementation()} {platform.python_version()}: wall time is "
        "the whole command (loading the problem, compiling or loading the cached numba "
        "code, solving, writing the results folder with its figures), solve the "
        "optimisation alone. Regenerate with `.venv/bin/python scripts/problems_table.py`.",
    ]
    return "\n".join(lines)


def parse_table(readme: str) -> dict[str, dict]:
    """The deterministic columns of the results table in ``readme``.

    Parameters
    ----------
    readme : str
        The text of ``problems/README.md``.

    Returns
    -------
    dict
        Problem stem to ``{"cost": float or None, "iterations": int or None,
        "method": str, "converged": bool}`` for every row between the
        markers (cost None for a failed row).

    Raises
    ------
    ValueError
        The markers are missing, or the table's header is not :data:`HEADER`.
    """
    rows = {}
    for stem, cells in _table_rows(readme):
        failed = cells[2].startswith("failed:")
        rows[stem] = {"cost": None if failed else float(cells[2]),
                      "iterations": None if failed else int(cells[3]),
                      "method": cells[4], "converged": cells[-1] == "yes"}
    return rows


def _table_rows(readme: str) -> list[tuple[str, list[str]]]:
    """(stem, cells) of every row of the results table in ``readme``.

    Raises
    ------
    ValueError
        The markers are missing, or the table's header is not :data:`HEADER`.
    """
    if START not in readme or END not in readme:
        raise ValueError(f"no {START} ... {END} block")
    body = readme.split(START, 1)[1].split(END, 1)[0]
    lines = [line for line in body.strip().splitlines() if line.startswith("|")]
    if not lines or lines[0] != HEADER:
        raise ValueError("the results table's header is not the one this script writes")
    rows = []
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows.append((re.fullmatch(r"`(.+)\.toml`", cells[0]).group(1), cells))
    return rows


def mismatches(row: dict | None, outcome: Outcome) -> list[str]:
    """How a table row differs from a fresh solve, in its deterministic columns.

    Parameters
    ----------
    row : dict or None
        The row of :func:`parse_table`, or None when the table has none.
    outcome : Outcome
        The fresh solve.

    Returns
    -------
    list of str
        One line per differing column (empty when the row is current): the
        method, the iterations and converged exactly, J to :data:`J_RTOL`.
    """
    if row is None:
        return [f"{outcome.stem}: no row in the table"]
    if outcome.cost is None or row["cost"] is None:
        if (outcome.cost is None) == (row["cost"] is None):
            return []
        return [f"{outcome.stem}: the table says J = {row['cost']}, the solve "
                f"{'failed' if outcome.cost is None else f'gives {outcome.cost!r}'}"]
    found = []
    for key, now in (("method", outcome.method), ("iterations", outcome.iterations),
                     ("converged", outcome.converged)):
        if row[key] != now:
            found.append(f"{outcome.stem}: {key} {row[key]!r} in the table, {now!r} now")
    if not math.isclose(row["cost"], outcome.cost, rel_tol=J_RTOL, abs_tol=0.0):
        found.append(f"{outcome.stem}: J {row['cost']!r} in the table, "
                     f"{outcome.cost!r} now (rel. tolerance {J_RTOL:g})")
    return found


def _outside(text: str) -> str:
    """``text`` without its results block (the descriptive part)."""
    if START in text and END in text:
        head, rest = text.split(START, 1)
        return head + rest.split(END, 1)[1]
    return text


def replace_between_markers(text: str, body: str) -> str:
    """Put ``body`` between the results markers of ``text``.

    Parameters
    ----------
    text : str
        The README's text.
    body : str
        The new text between the markers.

    Returns
    -------
    str
        ``text`` with the markers' content replaced; with a "Measured
        results" section appended when the markers are missing.
    """
    block = f"{START}\n{body}\n{END}"
    if START in text and END in text:
        head, rest = text.split(START, 1)
        _, tail = rest.split(END, 1)
        return head + block + tail
    return text.rstrip("\n") + "\n\n## Measured results\n\n" + block + "\n"


def problem_files(stems: list[str] | None = None) -> list[Path]:
    """The example files, all or those named.

    Parameters
    ----------
    stems : list of str, optional
        Problem names without ``.toml``.

    Returns
    -------
    list of Path
        Sorted by name.
    """
    files = sorted(PROBLEMS.glob("*.toml"))
    if stems:
        unknown = set(stems) - {f.stem for f in files}
        if unknown:
            raise SystemExit(f"unknown problems: {', '.join(sorted(unknown))}")
        files = [f for f in files if f.stem in stems]
    return files


def descriptions_of(files: list[Path], readme: str) -> dict[str, str]:
    """"What it shows" per file: the descriptive table's, else the file's title."""
    return {f.stem: header_line(f) for f in files} | describe(readme)


def kept_outcomes(readme: str) -> dict[str, Outcome]:
    """The rows of the current table as outcomes (for ``--only``: rows not re-solved).

    Parameters
    ----------
    readme : str
        The text of ``problems/README.md``.

    Returns
    -------
    dict
        Problem stem to its :class:`Outcome` as the table records it (failed
        rows are left out, so they are solved again).
    """
    kept = {}
    for stem, cells in _table_rows(readme):
        if cells[2].startswith("failed:"):
            continue
        kept[stem] = Outcome(stem=stem, cost=float(cells[2]), iterations=int(cells[3]),
                             converged=cells[-1] == "yes", wall_s=float(cells[5]),
                             solve_s=float(cells[6]), message="", method=cells[4])
    return kept


def main(argv: list[str] | None = None) -> int:
    """Solve every example and write (or check) the results table.

    Parameters
    ----------
    argv : list of str, optional
        ``--check``: compare the deterministic columns instead of writing.

    Returns
    -------
    int
        0 when every solve ran (and, with ``--check``, the table is current);
        1 otherwise.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="compare the table with fresh solves; write nothing")
    parser.add_argument("--only", nargs="+", metavar="NAME", default=None,
                        help="solve only these problems (names without .toml); the other "
                             "rows keep their measured values")
    args = parser.parse_args(argv)
    files = problem_files()
    readme = PROBLEMS_README.read_text(encoding="utf-8")
    command = mpdopt_command()
    kept = {} if args.only is None else kept_outcomes(readme)
    if args.only is not None:
        problem_files(args.only)  # unknown names are an error
    outcomes = []
    with tempfile.TemporaryDirectory(prefix="mpdopt-table-") as tmp:
        for path in files:
            if args.only is not None and path.stem not in args.only and path.stem in kept:
                outcomes.append(kept[path.stem])
                continue
            print(f"solving {path.name} ...", file=sys.stderr, flush=True)
            outcomes.append(solve(command, path, Path(tmp) / path.stem))
    if args.check:
        rows = parse_table(readme)
        found = [line for o in outcomes for line in mismatches(rows.get(o.stem), o)]
        found += [f"{stem}: a row without a problem file" for stem in
                  sorted(set(rows) - {f.stem for f in files})]
        print("\n".join(found) or "the table is current")
        return 1 if found else 0
    markdown = table(outcomes, descriptions_of(files, readme))
    print(markdown)
    PROBLEMS_README.write_text(replace_between_markers(readme, markdown), encoding="utf-8")
    return 0 if all(o.cost is not None for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
