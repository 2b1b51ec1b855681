"""Record, or check, what every example's solve gives: a refactoring guard.

A change meant to leave behaviour alone (an architecture change, a faster
kernel) must leave every example's ``summary.json`` as it was, timings
aside. This script solves each ``problems/*.toml`` (the MPC example too, as
its open-loop problem) in this process and keeps the summary without its
clock fields; ``--save`` writes them, ``--check`` compares them with a
saved file, value by value, floats bit for bit.

Usage::

    .venv/bin/python scripts/same_results.py --save /tmp/before.json
    # ... the change ...
    .venv/bin/python scripts/same_results.py --check /tmp/before.json

Exit status: 0 when every example gives what was saved, 1 otherwise (each
difference printed with its key path).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mpdopt_cli.api import solve  # noqa: E402
from mpdopt_cli.report.summary import json_safe, summary_dict  # noqa: E402

#: Summary keys that measure the machine, not the result (and the source
#: file's path, which names the checkout).
CLOCKS = {"timings", "wall_time_s", "source"}


def outcome(path: Path, backend: str | None) -> dict:
    """The example's summary without the fields that are timings."""
    result = solve(path, backend=backend)
    return _strip(json_safe(summary_dict(result)))


def _strip(value):
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items()
                if k not in CLOCKS and not k.endswith("_s")}
    if isinstance(value, list):
        return [_strip(v) for v in value]
    return value


def differences(before, after, path: str = "") -> list[str]:
    """Every key path where ``after`` is not ``before`` (floats exactly)."""
    if isinstance(before, dict) and isinstance(after, dict):
        out = []
        for key in sorted(set(before) | set(after)):
            where = f"{path}.{key}" if path else key
            if key not in after:
                out.append(f"{where}: gone")
            elif key not in before:
                out.append(f"{where}: new ({after[key]!r})")
            else:
                out += differences(before[key], after[key], where)
        return out
    if isinstance(before, list) and isinstance(after, list):
        if len(before) != len(after):
            return [f"{path}: {len(before)} items, now {len(after)}"]
        return [d for k, (b, a) in enumerate(zip(before, after))
                for d in differences(b, a, f"{path}[{k}]")]
    return [] if before == after else [f"{path}: {before!r} -> {after!r}"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--save", metavar="JSON", help="write every example's summary here")
    what.add_argument("--check", metavar="JSON", help="compare with a file written by --save")
    parser.add_argument("--backend", default=None, help="backend for every solve (default: auto)")
    parser.add_argument("names", nargs="*", help="example names (default: every example)")
    args = parser.parse_args(argv)
    paths = sorted((ROOT / "problems").glob("*.toml"))
    if args.names:
        paths = [p for p in paths if p.stem in args.names]
    saved = json.loads(Path(args.check).read_text()) if args.check else {}
    found, bad = {}, 0
    for path in paths:
        found[path.stem] = outcome(path, args.backend)
        if args.check:
            if path.stem not in saved:
                print(f"{path.stem}: not in {args.check}")
                continue
            diff = differences(saved[path.stem], found[path.stem])
            bad += bool(diff)
            print(f"{path.stem}: " + ("same" if not diff else "DIFFERENT"), flush=True)
            for line in diff:
                print(f"    {line}")
        else:
            print(f"{path.stem}: J {found[path.stem].get('cost')!r}, "
                  f"{found[path.stem].get('iterations')} iterations", flush=True)
    if args.save:
        Path(args.save).write_text(json.dumps(found, indent=1, sort_keys=True) + "\n")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
