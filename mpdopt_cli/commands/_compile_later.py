"""Compile a model's specialised kernels in the background, for its next solve.

``backend = "auto"`` solves a model whose numba kernels are not compiled
yet on the tape (:func:`mpdopt_cli.backends.tape_backend.auto_backend`):
the same iterations and J, no compile first, but each evaluation is
several times slower (``bench/tape.md``).  After such a solve, ``mpdopt
solve`` starts this module as a detached, low-priority process
(:func:`start`) that compiles the kernels of the file's method into the
cache, so that the next solve of the same model runs them.

Run as ``python -m mpdopt_cli.commands._compile_later FILE [--set K=V ...]
[--method M]``; it writes nothing but the cache.  ``MPDOPT_BACKGROUND_COMPILE=0``
turns the background compile off (the test suite does).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path

#: A lock younger than this is a compile still under way (seconds).
LOCK_AGE_S = 1800.0


def enabled() -> bool:
    """Whether a solve may start a background compile (``MPDOPT_BACKGROUND_COMPILE``)."""
    return os.environ.get("MPDOPT_BACKGROUND_COMPILE", "1").strip().lower() not in (
        "0", "no", "false", "off", "")


def _lock(file: Path, overrides: list[str], method: str) -> Path:
    from ..cache import cache_dir

    key = hashlib.sha256(Path(file).read_bytes() + repr((overrides, method)).encode())
    return cache_dir() / f"compiling_{key.hexdigest()[:24]}.lock"


def start(file: Path, overrides: list[str], method: str) -> int | None:
    """Start the detached compile of ``file``'s kernels; its pid, or None.

    None where it is turned off, where the same compile is already under
    way (its lock is younger than :data:`LOCK_AGE_S`), or where the lock
    cannot be written (an unusable cache folder: nothing to compile into).
    """
    if not enabled():
        return None
    try:
        lock = _lock(file, overrides, method)
        lock.parent.mkdir(parents=True, exist_ok=True)
        try:
            if time.time() - lock.stat().st_mtime < LOCK_AGE_S:
                return None
            lock.unlink()
        except FileNotFoundError:
            pass
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.close(fd)
    except OSError:
        return None
    args = [sys.executable, "-m", "mpdopt_cli.commands._compile_later", str(file),
            "--method", method, "--lock", str(lock)]
    for item in overrides:
        args += ["--set", item]
    try:
        proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True,
                                close_fds=True)
    except OSError:
        lock.unlink(missing_ok=True)
        return None
    return proc.pid


def main(argv: list[str] | None = None) -> int:
    """Compile (or load) every kernel the file's method calls, then mark them ready."""
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", type=Path)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--method", required=True)
    parser.add_argument("--lock", type=Path)
    args = parser.parse_args(argv)
    try:
        os.nice(10)  # the user's own work first
    except OSError:
        pass
    try:
        from .. import api
        from ..spec import load_problem

        problem = load_problem(args.file, args.overrides)
        problem.solver.method = args.method
        # the numba backend compiles the method's kernels and records them
        # ready (api.Prepared); a failure leaves the model on the tape
        api.prepare(problem, backend="numba")
        return 0
    except Exception:  # noqa: BLE001 - nobody to tell: the next solve stays on the tape
        return 1
    finally:
        if args.lock is not None:
            args.lock.unlink(missing_ok=True)


if __name__ == "__main__":
    raise SystemExit(main())
