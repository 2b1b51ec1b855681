"""Draw, or check, the key tables of ``docs/format.md`` from the pydantic models.

``docs/format.md`` is the file format's reference, section by section; each
section's table of keys lies between the markers::

    <!-- keys of section N (scripts/format_doc.py) -->
    ...
    <!-- end of keys -->

and is drawn from :mod:`mpdopt_cli.spec.models` (type, default, description),
so the reference cannot drift from what the loader accepts.

Usage::

    .venv/bin/python scripts/format_doc.py          # rewrite the tables in place
    .venv/bin/python scripts/format_doc.py --check  # exit 1 when a table is stale
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mpdopt_cli.spec.load import keys_table_markdown  # noqa: E402

DOC = ROOT / "docs" / "format.md"
_BLOCK = re.compile(r"(<!-- keys of section (\d) \(scripts/format_doc.py\) -->\n)(.*?)"
                    r"(<!-- end of keys -->)", re.S)


def section_of(path: str) -> int:
    """The section of ``docs/format.md`` that documents the key ``path``."""
    if path == "mpc" or path.startswith("mpc."):
        return 8
    if path in ("phases[].guard", "phases[].reset"):
        return 7
    if (path == "state_bounds" or path.startswith("phases[].path_constraints")
            or path in ("phases[].point_constraint.hard", "solver.constraint_tol")):
        return 6
    if path in ("horizon", "time_weight", "bounds", "phases[].optimize_duration",
                "phases[].duration_bounds"):
        return 5
    if path.startswith("output.animation"):
        return 4
    if path == "output" or path.startswith("output."):
        return 3
    return 1


def render(text: str) -> str:
    """``text`` with every key table drawn afresh."""
    def table(match: re.Match) -> str:
        number = int(match.group(2))
        body = keys_table_markdown(lambda path: section_of(path) == number)
        return match.group(1) + body + match.group(4)
    return _BLOCK.sub(table, text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check; exit 1 when stale")
    args = parser.parse_args(argv)
    old = DOC.read_text(encoding="utf-8")
    new = render(old)
    if args.check:
        if new != old:
            print(f"{DOC.relative_to(ROOT)}: a key table is stale; run scripts/format_doc.py")
            return 1
        return 0
    DOC.write_text(new, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
