"""Regenerate the gallery of example problems.

Solves every ``problems/*.toml`` with the installed ``mpdopt`` command,
copies its ``states.png`` and ``controls.png`` (and the animation of the
examples listed in ``ANIMATED``) into ``docs/gallery/``, prints a markdown
table of the measured results and writes it into ``problems/README.md``
between the ``<!-- results:start -->`` and ``<!-- results:end -->`` markers
(the table of ``scripts/problems_table.py``, which writes it without the
figures).

Run from anywhere::

    .venv/bin/python scripts/gallery.py            # all problems
    .venv/bin/python scripts/gallery.py rover-upright cartpole-swingup

Naming problems solves only those and rewrites only their figures; the
table in ``problems/README.md`` is rewritten only by a run over all of them.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
# The table has one writer, whose deterministic columns the tests check.
from problems_table import (END, PROBLEMS, PROBLEMS_README, ROOT, START,  # noqa: E402,F401
                            Outcome, describe, descriptions_of, header_line,
                            mpdopt_command, problem_files, replace_between_markers,
                            table)
from problems_table import solve as solve_into  # noqa: E402

GALLERY = ROOT / "docs" / "gallery"

#: Examples whose ``animation.gif`` is copied too (if small enough).
ANIMATED = ("rover-upright-smooth",)
#: A larger GIF is left out of the repository (bytes).
MAX_GIF_BYTES = 1_500_000
#: The figures every results folder has.
FIGURES = ("states.png", "controls.png")


def solve(command: list[str], path: Path, workdir: Path) -> tuple[Outcome, Path]:
    """Solve one problem file into ``workdir/<stem>``.

    Parameters
    ----------
    command : list of str
        The ``mpdopt`` command.
    path : Path
        The problem file.
    workdir : Path
        A scratch folder.

    Returns
    -------
    Outcome
        The measured results (cost None when the command failed).
    Path
        The results folder.
    """
    out = workdir / path.stem
    return solve_into(command, path, out), out


def copy_figures(outcome: Outcome, results: Path) -> list[Path]:
    """Copy a solve's figures into ``docs/gallery/<stem>-<figure>``.

    Parameters
    ----------
    outcome : Outcome
        The solve (only its stem is used).
    results : Path
        Its results folder.

    Returns
    -------
    list of Path
        The files written.
    """
    names = list(FIGURES)
    if outcome.stem in ANIMATED:
        gif = results / "animation.gif"
        if gif.is_file() and gif.stat().st_size <= MAX_GIF_BYTES:
            names.append(gif.name)
        elif gif.is_file():
            print(f"{outcome.stem}: animation.gif is {gif.stat().st_size} bytes, not copied")
    written = []
    for name in names:
        source = results / name
        if source.is_file():
            target = GALLERY / f"{outcome.stem}-{name}"
            shutil.copyfile(source, target)
            written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    """Solve the examples, copy their figures and write the results table.

    Parameters
    ----------
    argv : list of str, optional
        Problem stems to solve (default: all of ``problems/*.toml``).

    Returns
    -------
    int
        0 when every solve ran, 1 when one failed.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stems", nargs="*", help="problem names (default: all)")
    args = parser.parse_args(argv)
    files = problem_files(args.stems)
    GALLERY.mkdir(parents=True, exist_ok=True)
    readme = PROBLEMS_README.read_text(encoding="utf-8")
    descriptions = descriptions_of(files, readme)
    command = mpdopt_command()
    outcomes = []
    with tempfile.TemporaryDirectory(prefix="mpdopt-gallery-") as tmp:
        for path in files:
            print(f"solving {path.name} ...", file=sys.stderr, flush=True)
            outcome, results = solve(command, path, Path(tmp))
            outcomes.append(outcome)
            if outcome.cost is not None:
                for written in copy_figures(outcome, results):
                    print(f"  wrote {written.relative_to(ROOT)}", file=sys.stderr)
    markdown = table(outcomes, descriptions)
    print(markdown)
    if not args.stems:
        PROBLEMS_README.write_text(replace_between_markers(readme, markdown), encoding="utf-8")
    return 0 if all(o.cost is not None for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
