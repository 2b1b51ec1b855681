"""The expression type of the problem file, shared by every table that takes one.

A value is a finite number or a non-empty string of Python-style arithmetic
(parsed later by the whitelisted parser, never executed).  One validator
serves every model, so the key table names each such key an "expression".
"""

from __future__ import annotations

import math
import numbers
from typing import Annotated, Any

from pydantic import PlainValidator, WithJsonSchema

from ..errors import ProblemError
from .matrices import is_number, show_value


def _check_expr(value: Any) -> float | int | str:
    # bool is an int in Python, but `true` is not an expression.
    if isinstance(value, numbers.Integral) and is_number(value):
        return int(value)
    if is_number(value):
        x = float(value)
        if not math.isfinite(x):
            raise ProblemError(f"expected a finite number or an expression string, got {x!r}")
        return x
    if isinstance(value, str):
        if not value.strip():
            raise ProblemError("an expression may not be empty")
        return value
    raise ProblemError(f"expected a number or an expression string, got {show_value(value)}")


_NUMBER_SCHEMA = {"type": "number"}
_EXPR_SCHEMA = {"anyOf": [_NUMBER_SCHEMA, {"type": "string"}]}

#: A number or a string of Python-style arithmetic (never executed).
Expr = Annotated[float | int | str, PlainValidator(_check_expr), WithJsonSchema(_EXPR_SCHEMA)]
