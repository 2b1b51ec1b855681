"""The one renderer of the generated kernels' templates.

A template is the text of a valid Python module (it parses as it stands, so
linters and editors read it; its functions assign their sizes from their
arguments, ``n = X.shape[1]``) with named placeholders, ``__NAME__`` in
capitals:

* inline, anywhere in a line, even inside a name (``rhs___I__`` becomes
  ``rhs_0`` for ``I=0``): replaced by the value's text;
* a block, alone on its line (``        __STEP__``): replaced by the value's
  lines, each indented as the placeholder; an empty value removes the line.

Sizes become literals in one way, for the templates and for the sized copy
of the Riccati recursion alike: the top-level assignments of a size's name
in a function (``n = X.shape[1]``) get the size as their right-hand side
(``n = 3``), so that the loops over it have a known length and numba unrolls
them.  The assignments are found in the parsed source, not by matching text.
"""

from __future__ import annotations

import ast
import re

__all__ = ["render"]

#: A block placeholder (alone on its line) or an inline one.
_PLACEHOLDER = re.compile(r"^( *)__([A-Z][A-Z0-9]*)__\n|__([A-Z][A-Z0-9]*)__", re.M)


def render(template: str, sizes: dict[str, int] | None = None, **values) -> str:
    """The source of ``template`` with its placeholders and sizes filled in.

    Parameters
    ----------
    template : str
        Python source with ``__NAME__`` placeholders (see the module docstring).
    sizes : dict, optional
        Name → int: every function's top-level assignment to that name gets
        the literal as its value.
    **values
        Placeholder name (without the underscores) → its text (``str()`` of
        anything else); names the template does not use are ignored (a
        tableau's fragments are passed whole).

    Returns
    -------
    str

    Raises
    ------
    ValueError
        A placeholder without a value or a size assigned nowhere: the
        template and its caller disagree.
    """
    def fill(match: re.Match) -> str:
        name = match.group(2) or match.group(3)
        if name not in values:
            raise ValueError(f"template placeholder __{name}__ has no value")
        text = str(values[name])
        if match.group(2) is None:
            return text
        if not text:
            return ""
        indent = match.group(1)
        return "".join(f"{indent}{line}\n" if line else "\n" for line in text.split("\n"))

    source = _PLACEHOLDER.sub(fill, template)
    return literal_sizes(source, sizes) if sizes else source


def literal_sizes(source: str, sizes: dict[str, int]) -> str:
    """``source`` with each function's top-level ``name = ...`` of a size set to its literal.

    Only the right-hand side changes (a comment after it stays).  Every size
    must be assigned somewhere.
    """
    tree = ast.parse(source)
    lines = source.split("\n")
    found: set[str] = set()
    spans = []
    for node in ast.walk(tree):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for stmt in node.body:
            if (isinstance(stmt, ast.Assign) and len(stmt.targets) == 1
                    and isinstance(stmt.targets[0], ast.Name) and stmt.targets[0].id in sizes):
                value = stmt.value
                if value.lineno != value.end_lineno:
                    raise ValueError(f"size {stmt.targets[0].id} is assigned over several lines")
                found.add(stmt.targets[0].id)
                spans.append((value.lineno - 1, value.col_offset, value.end_col_offset,
                              repr(int(sizes[stmt.targets[0].id]))))
    missing = sorted(set(sizes) - found)
    if missing:
        raise ValueError(f"sizes assigned in no function of the template: {', '.join(missing)}")
    # the offsets count UTF-8 bytes (comments hold non-ASCII text)
    for row, start, end, literal in sorted(spans, reverse=True):
        raw = lines[row].encode()
        lines[row] = (raw[:start] + literal.encode() + raw[end:]).decode()
    return "\n".join(lines)
