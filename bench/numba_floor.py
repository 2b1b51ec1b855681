"""numba's own start-up cost: ``python numba_floor.py`` (run twice, the second cached).

Times, in a fresh interpreter, importing numba and the first call of a
trivial ``@njit(cache=True)`` function (compiled, or loaded from numba's
cache in ``NUMBA_CACHE_DIR``): the floor under any cached compile of a
numba backend, since every process pays numba's initialisation once.
Prints one JSON object.
"""

import json
import time

start = time.perf_counter()
import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

import_s = time.perf_counter() - start


@njit(cache=True)
def _first(x):
    return x[0] + 1.0


start = time.perf_counter()
_first(np.zeros(3))
print(json.dumps({"import_s": import_s, "first_call_s": time.perf_counter() - start}))
