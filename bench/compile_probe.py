"""Time one compile in a fresh interpreter: ``python compile_probe.py PROBLEM``.

Prints one JSON object: seconds to import mpdopt, to load the file, to
prepare the numba backend (``compile_s``: sympy model, code generation and
the numba compile or cache load) and its backend part, and whether the
generated module was written now (a cold compile).  The cache folder is the
caller's ``MPDOPT_CACHE_DIR``.
"""

from __future__ import annotations

import json
import sys
import time

start = time.perf_counter()
import mpdopt_cli  # noqa: E402

import_s = time.perf_counter() - start


def main(path: str) -> None:
    t = time.perf_counter()
    problem = mpdopt_cli.load_problem(path)
    load_s = time.perf_counter() - t
    prep = mpdopt_cli.prepare(problem, backend="numba")
    t = time.perf_counter()
    prep.layout.fun(prep.layout.initial())
    first_eval_s = time.perf_counter() - t
    print(json.dumps({"import_s": import_s, "load_s": load_s, "compile_s": prep.compile_s,
                      "backend_s": getattr(prep.backend, "compile_time", float("nan")),
                      "kernels_s": prep.kernels_s,
                      "cold": bool(getattr(prep.backend, "cold", False)),
                      "first_eval_s": first_eval_s}))


if __name__ == "__main__":
    main(sys.argv[1])
