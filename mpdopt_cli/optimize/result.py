"""The result of a minimisation: scipy's ``OptimizeResult``, without importing scipy."""

from __future__ import annotations

import numpy as np


class OptimizeResult(dict):
    """The outcome of a minimisation: a dict whose keys are also attributes.

    The same container as scipy's ``OptimizeResult`` (same keys, same
    printed form), defined here because importing ``scipy.optimize`` alone
    costs more start-up time than a cached solve spends optimising.
    """

    #: Keys printed first, in this order (scipy's order); the others follow.
    _ORDER = ("message", "success", "status", "fun", "funl", "x", "xl", "col_ind", "nit",
              "lower", "upper", "eqlin", "ineqlin", "converged", "flag", "function_calls",
              "iterations", "root")
    #: Keys never printed (redundant with others, as in scipy).
    _OMIT = frozenset({"slack", "con", "crossover_nit", "_order_keys"})

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError as e:
            raise AttributeError(name) from e

    __setattr__ = dict.__setitem__
    __delattr__ = dict.__delitem__

    def __dir__(self):
        return list(self.keys())

    def __repr__(self):
        if not self.keys():
            return type(self).__name__ + "()"
        return _format(self, 0, 1)


def _rank(item) -> int:
    name = item[0].lower()
    order = OptimizeResult._ORDER
    return order.index(name) if name in order else len(order)


def _format(value, indent: int, pad: int) -> str:
    """scipy's layout of a result: right-aligned keys, values indented under them."""
    if isinstance(value, dict):
        width = max(map(len, value.keys())) + pad
        items = sorted((kv for kv in value.items() if kv[0] not in OptimizeResult._OMIT),
                       key=_rank)
        return "\n".join(k.rjust(width) + ": "
                         + _format(v, width + indent + 2, 0).replace("\n", "\n" + " " * (width + 2))
                         for k, v in items)
    with np.printoptions(linewidth=76 - indent, edgeitems=2, threshold=12,
                         formatter={"float_kind": _float10}):
        return str(value)


def _float10(x) -> str:
    """A float in exactly ten characters (scipy's result format)."""
    if np.isposinf(x):
        return "       inf"
    if np.isneginf(x):
        return "      -inf"
    if np.isnan(x):
        return "       nan"
    return np.format_float_scientific(x, precision=3, pad_left=2, unique=False)
