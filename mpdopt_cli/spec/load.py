"""Reading a problem file (TOML or YAML) into a validated :class:`Problem`.

Every failure, from a missing file to a weight that is not positive
semidefinite, becomes one :class:`~mpdopt_cli.errors.ProblemError` naming the
file and the key path; pydantic's ``ValidationError`` never leaves this module.
"""

from __future__ import annotations

import functools
import os
import re
import stat
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ValidationError

from ..errors import ProblemError, did_you_mean, join_key_path
from .matrices import show_value
from .models import Problem
from .overrides import apply_overrides

if TYPE_CHECKING:
    import yaml

SUFFIXES = (".toml", ".yaml", ".yml")

#: Largest problem file read, in bytes (the examples are under 10 kB).
MAX_FILE_BYTES = 1_000_000
#: Deepest nesting of tables and lists in a problem file (the format itself
#: needs 5: ``phases[0].descriptor.mass_matrix[i][j]``).
MAX_NESTING = 32
#: Most values a YAML file may stand for once its aliases are expanded: an
#: alias is a reference, so a few kB of ``&a [*b, *b, ...]`` can stand for
#: billions of values that validation would walk one by one.
MAX_YAML_NODES = 100_000


def load_problem(path: str | Path, overrides: Sequence[str] = ()) -> Problem:
    """Read, override and validate a problem file.

    Parameters
    ----------
    path : str or Path
        A ``.toml``, ``.yaml`` or ``.yml`` file.
    overrides : sequence of str, optional
        ``KEY=VALUE`` strings (``--set``), applied before validation.

    Returns
    -------
    Problem
        The validated problem; ``problem.source`` is ``str(path)``.

    Raises
    ------
    ProblemError
        For an unknown extension, a missing or unreadable file, a syntax
        error (with its line), a bad override or any invalid key.
    """
    path = Path(path)
    data = apply_overrides(read_file(path), overrides)
    try:
        problem = problem_from_dict(data, file=path)
    except ProblemError as exc:
        raise attribute_override(exc, overrides) from None
    problem.overrides = list(overrides)
    return problem


def attribute_override(exc: ProblemError, overrides: Sequence[str]) -> ProblemError:
    """Name ``--set KEY=VALUE`` instead of the file when the error is at or below KEY.

    The value at fault was written on the command line, not in the file; the
    last override of a key is the one in effect.
    """
    from .overrides import parse_key
    if not exc.path:
        return exc
    for item in reversed(list(overrides)):
        key = item.partition("=")[0].strip()
        try:
            written = format_path(parse_key(key))
        except ProblemError:
            continue
        if exc.path == written or exc.path.startswith((written + ".", written + "[")):
            return ProblemError(exc.message, file=f"--set {item.strip()}", path=exc.path,
                                hint=exc.hint)
    return exc


def read_file(path: str | Path) -> dict[str, Any]:
    """Parse a problem file into plain dicts and lists, without validating it."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ProblemError(f"unknown file type '{suffix or path.name}'; a problem file "
                           "ends in .toml, .yaml or .yml", file=path)
    try:
        raw = _read_bounded(path)
        text = raw.decode("utf-8")
    except FileNotFoundError:
        raise ProblemError("no such file", file=path) from None
    except UnicodeDecodeError as exc:
        raise ProblemError(f"the file is not UTF-8 text ({exc.reason} at byte {exc.start})",
                           file=path) from None
    except OSError as exc:
        raise ProblemError(f"cannot read the file: {exc.strerror or exc}", file=path) from None
    # Editors on Windows start UTF-8 files with a byte-order mark; it is not content.
    text = text.removeprefix("\ufeff")
    too_deep = (f"the file is nested too deeply (tables and lists at most {MAX_NESTING} "
                "levels deep)")
    try:
        if suffix == ".toml":
            try:
                data = tomllib.loads(text)
            except tomllib.TOMLDecodeError as exc:
                # The message already ends in "(at line L, column C)".
                raise ProblemError(f"TOML syntax error: {exc}", file=path) from None
        else:
            import yaml

            try:
                data = yaml.load(text, Loader=_yaml()[1])  # noqa: S506 - a SafeLoader
            except yaml.YAMLError as exc:
                raise ProblemError(_yaml_message(exc), file=path) from None
    except RecursionError:
        # Both parsers recurse once per level; far below this depth the
        # nesting check below gives the message instead.
        raise ProblemError(too_deep, file=path) from None
    if _nesting(data) > MAX_NESTING:
        raise ProblemError(too_deep, file=path)
    if not isinstance(data, dict):
        raise ProblemError("the file must hold a table of keys (name, states, controls, "
                           f"initial, phases, ...) at the top level, got {show_value(data)}",
                           file=path)
    return data


def _read_bounded(path: Path) -> bytes:
    """The file's bytes; only a regular file of at most MAX_FILE_BYTES.

    A device (a link to ``/dev/zero``), a pipe or a folder would never end or
    never answer, so the kind is checked before the file is opened for reading
    (``O_NONBLOCK``: opening a pipe with no writer does not wait) and the read
    stops one byte past the limit whatever the size the file claims.
    """
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        info = os.fstat(fd)
        if stat.S_ISDIR(info.st_mode):
            raise IsADirectoryError(21, "it is a folder, not a file")
        if not stat.S_ISREG(info.st_mode):
            raise OSError(0, "not a regular file (a device, a pipe or a socket)")
        if info.st_size > MAX_FILE_BYTES:
            raise OSError(0, f"the file has {info.st_size} bytes; a problem file has at "
                             f"most {MAX_FILE_BYTES}")
        chunks, size = [], 0
        while size <= MAX_FILE_BYTES:
            chunk = os.read(fd, MAX_FILE_BYTES + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > MAX_FILE_BYTES:
            raise OSError(0, f"the file has more than {MAX_FILE_BYTES} bytes, the most "
                             "a problem file may have")
        return b"".join(chunks)
    finally:
        os.close(fd)


def _nesting(data: Any) -> int:
    """Depth of nested tables and lists (a scalar is 0), walked without recursion."""
    deepest, stack = 0, [(data, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict):
            children = node.values()
        elif isinstance(node, list):
            children = node
        else:
            continue
        deepest = max(deepest, depth)
        if deepest > MAX_NESTING:
            return deepest
        stack.extend((child, depth + 1) for child in children)
    return deepest


def problem_from_dict(data: Any, *, file: str | Path | None = None) -> Problem:
    """Validate a problem given as plain dicts and lists.

    Parameters
    ----------
    data : dict
        The content of a problem file.
    file : str or Path, optional
        Where it came from; named in errors and kept as ``problem.source``.

    Returns
    -------
    Problem

    Raises
    ------
    ProblemError
        The first problem found, with its key path, and how many more there are.
    """
    if not isinstance(data, dict):
        raise ProblemError(f"a problem is a table of keys, got {show_value(data)}", file=file)
    try:
        problem = Problem.model_validate(data)
    except ValidationError as exc:
        raise validation_error(exc, data, file=file) from None
    except ProblemError as exc:
        raise exc.with_context(file=file) from None
    problem.source = None if file is None else str(file)
    return problem


# --- pydantic's errors, in the user's words -------------------------------------

_EXPECTED = {
    "int_type": "an integer", "int_parsing": "an integer", "int_from_float": "an integer",
    "float_type": "a number", "float_parsing": "a number", "finite_number": "a finite number",
    "string_type": "a string", "bool_type": "true or false", "bool_parsing": "true or false",
    "list_type": "a list", "tuple_type": "a list", "set_type": "a list",
    "dict_type": "a table", "model_type": "a table", "model_attributes_type": "a table",
}
_BOUND = {"greater_than": ("gt", ">"), "greater_than_equal": ("ge", ">="),
          "less_than": ("lt", "<"), "less_than_equal": ("le", "<=")}


def validation_error(exc: ValidationError, data: Any, *,
                     file: str | Path | None = None) -> ProblemError:
    """Turn a pydantic ``ValidationError`` into one :class:`ProblemError`.

    The first error is reported; the message ends in ``"(and N more
    problems)"`` when there are more.
    """
    errors = exc.errors(include_url=False)
    first = errors[0]
    parts = user_loc(first["loc"], data, first["type"])
    path = format_path(parts)
    hint = None
    cause = (first.get("ctx") or {}).get("error")
    if first["type"] == "value_error" and isinstance(cause, ProblemError):
        message, hint = cause.message, cause.hint
        path = join_key_path(path, cause.path)
    else:
        message = _message(first, parts)
    if len(errors) > 1:
        more = len(errors) - 1
        message += f" (and {more} more problem{'s' if more > 1 else ''})"
    return ProblemError(message, file=file, path=path or None, hint=hint)


def user_loc(loc: tuple[Any, ...], data: Any, kind: str = "") -> list[str | int]:
    """Keep the parts of pydantic's ``loc`` that are keys or indices of ``data``.

    pydantic adds the names of union members and validators (``'float'``,
    ``'function-after[...]'``, tags) to ``loc``; walking the data alongside
    tells them from the user's keys. A missing key is kept as the last part.
    """
    parts: list[str | int] = []
    node = data
    for i, part in enumerate(loc):
        if isinstance(node, dict) and part in node:
            parts.append(part)
            node = node[part]
        elif isinstance(part, int) and isinstance(node, (list, tuple)) and 0 <= part < len(node):
            parts.append(part)
            node = node[part]
        elif (kind == "missing" and i == len(loc) - 1 and isinstance(node, dict)
              and isinstance(part, str)):
            parts.append(part)
    return parts


def format_path(parts: Sequence[str | int]) -> str:
    """``["phases", 1, "dynamics", "dphi"]`` -> ``"phases[1].dynamics.dphi"``."""
    text = ""
    for part in parts:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text


def _message(err: dict[str, Any], parts: list[str | int]) -> str:
    kind, ctx, given = err["type"], err.get("ctx") or {}, err.get("input")
    if kind == "missing":
        if err["loc"] and isinstance(err["loc"][-1], int):
            return f"too few entries: entry [{err['loc'][-1]}] is missing"
        model = model_at(parts[:-1]) if parts else None
        field = model.model_fields.get(str(parts[-1])) if model is not None else None
        about = f" ({field.description})" if field is not None and field.description else ""
        return f"missing required key{about}"
    if kind == "extra_forbidden":
        key = str(parts[-1]) if parts else str(err["loc"][-1])
        model = model_at(parts[:-1])
        allowed = list(model.model_fields) if model is not None else []
        listing = f"; allowed keys: {', '.join(allowed)}" if allowed else ""
        return f"unknown key '{key}'{did_you_mean(key, allowed)}{listing}"
    if kind == "literal_error":
        choices = re.findall(r"'([^']*)'", ctx.get("expected", ""))
        return (f"expected {ctx.get('expected')}, got {show_value(given)}"
                f"{did_you_mean(given, choices) if isinstance(given, str) else ''}")
    if kind in _BOUND:
        name, sign = _BOUND[kind]
        limit = ctx.get(name)
        if isinstance(limit, float) and limit.is_integer():
            limit = int(limit)
        return f"must be {sign} {limit}, got {show_value(given)}"
    if kind in ("too_short", "too_long"):
        word = "at least" if kind == "too_short" else "at most"
        limit = ctx.get("min_length" if kind == "too_short" else "max_length")
        return (f"needs {word} {limit} entr{'y' if limit == 1 else 'ies'}, "
                f"got {ctx.get('actual_length')}")
    if kind == "string_pattern_mismatch":
        return f"must match {ctx.get('pattern')}, got {show_value(given)}"
    if kind == "string_too_short":
        return "may not be empty"
    if kind in _EXPECTED:
        return f"expected {_EXPECTED[kind]}, got {show_value(given)}"
    return str(err.get("msg", "invalid value"))


def model_at(parts: Sequence[str | int]) -> type[BaseModel] | None:
    """The model (table) found at a key path of a problem file, or None."""
    model: type[BaseModel] | None = Problem
    for part in parts:
        if isinstance(part, int):
            continue
        if model is None or part not in model.model_fields:
            return None
        model = find_model(model.model_fields[part].annotation)
    return model


def find_model(annotation: Any) -> type[BaseModel] | None:
    """The first pydantic model inside a type annotation (list, Optional, ...)."""
    import typing
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = find_model(arg)
        if found is not None:
            return found
    return None


# --- YAML -------------------------------------------------------------------------

@functools.cache
def _yaml() -> tuple[type, type]:
    """The YAML error and loader classes, built on first use.

    PyYAML is imported only when a YAML file is read: a TOML file, and every
    command that reads no file, start without it.
    """
    import yaml

    class _YamlLimit(yaml.MarkedYAMLError):
        """A YAML document that is well-formed but beyond what a problem file may cost."""

    class _YamlLoader(yaml.SafeLoader):
        """SafeLoader that reads ``1e-3`` as a number (YAML 1.2), refuses duplicate keys
        and refuses a document whose aliases expand to more than MAX_YAML_NODES values."""

        _depth = 0

        def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:
            # Refused as soon as the parser gets there: the scanner's cost grows
            # with the square of the depth, so a 3,000-deep file took seconds.
            self._depth += 1
            try:
                if self._depth > MAX_NESTING + 1:
                    raise _YamlLimit(
                        None, None, f"the file is nested too deeply (tables and lists at most "
                        f"{MAX_NESTING} levels deep)", self.peek_event().start_mark)
                return super().compose_node(parent, index)
            finally:
                self._depth -= 1

        def compose_document(self) -> yaml.Node | None:
            node = super().compose_document()
            if node is not None:
                _expanded_size(node)
            return node

        def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
            seen: set[Any] = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=deep)
                try:
                    duplicate = key in seen
                    seen.add(key)
                except TypeError:  # an unhashable key: the base class reports it
                    continue
                if duplicate:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key '{key}'", key_node.start_mark)
            return super().construct_mapping(node, deep=deep)

    # YAML 1.1 (PyYAML) wants a dot in a float ("1.0e-3"); users write "1e-3".
    _YamlLoader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
        list("-+0123456789"))

    return _YamlLimit, _YamlLoader


def _expanded_size(root: yaml.Node) -> int:
    """Number of values the node graph stands for, each alias expanded.

    An alias is the very node object of its anchor, so the size of each node
    is counted once (memoised) and the walk costs the size of the file, not
    of its expansion.  A node that contains itself (``&a [*a]``) is refused.
    """
    import yaml

    limit = _yaml()[0]
    sizes: dict[int, int] = {}
    open_nodes: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if isinstance(node, yaml.SequenceNode):
            children = node.value
        elif isinstance(node, yaml.MappingNode):
            children = [n for pair in node.value for n in pair]
        else:
            sizes[key] = 1
            continue
        if done:
            open_nodes.discard(key)
            sizes[key] = 1 + sum(sizes[id(c)] for c in children)
            if sizes[key] > MAX_YAML_NODES:
                raise limit(
                    None, None, f"the aliases of this document expand to more than "
                    f"{MAX_YAML_NODES} values", node.start_mark)
            continue
        if key in sizes:
            continue
        if key in open_nodes:
            raise limit(
                None, None, "an alias refers to a table or list that contains it",
                node.start_mark)
        open_nodes.add(key)
        stack.append((node, True))
        for child in children:
            if id(child) in open_nodes:
                raise limit(
                    None, None, "an alias refers to a table or list that contains it",
                    child.start_mark)
            if id(child) not in sizes:
                stack.append((child, False))
    return sizes[id(root)]


def _yaml_message(exc: yaml.YAMLError) -> str:
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    if isinstance(exc, _yaml()[0]):
        return f"{problem} (at line {mark.line + 1}, column {mark.column + 1})"
    if mark is not None:
        return f"YAML syntax error at line {mark.line + 1}, column {mark.column + 1}: {problem}"
    return f"YAML syntax error: {problem}"


# --- JSON Schema and the key table of the README ------------------------------------

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


def problem_json_schema() -> dict[str, Any]:
    """The JSON Schema of a problem file (``mpdopt schema``, ``schemas/problem.schema.json``).

    Cross-key rules (one dynamics form, a value for every state, weight
    shapes, ...) are checked by :func:`problem_from_dict`, not by the schema.
    """
    schema = Problem.model_json_schema()
    schema.pop("title", None)
    return {"$schema": SCHEMA_DIALECT, "title": "mpdopt problem file", **schema}


def keys_table_markdown(select=None) -> str:
    """A markdown table of the problem file's keys: key path, type, default and description.

    Parameters
    ----------
    select : callable, optional
        ``select(path) -> bool`` on a key path such as ``"phases[].guard"``:
        the rows kept (default: every key).  ``docs/format.md`` draws each
        section's table with one.
    """
    rows = ["| key | type | default | description |", "|---|---|---|---|"]
    _rows(Problem, "", rows, select or (lambda path: True))
    return "\n".join(rows) + "\n"


def _rows(model: type[BaseModel], prefix: str, rows: list[str], select) -> None:
    import typing
    for name, field in model.model_fields.items():
        path = prefix + name
        sub = find_model(field.annotation)
        many = sub is not None and typing.get_origin(field.annotation) is list
        if not select(path):
            if sub is not None:
                _rows(sub, f"{path}[]." if many else f"{path}.", rows, select)
            continue
        kind = type_name(field.annotation, field.metadata)
        if field.is_required():
            default = "required"
        else:
            value = field.get_default(call_default_factory=True)
            default = "" if isinstance(value, BaseModel) else f"`{_toml(value)}`"
        text = (field.description or "").replace("|", "\\|")
        rows.append(f"| `{path}` | {kind.replace('|', chr(92) + '|')} | {default} | {text} |")
        if sub is not None:
            _rows(sub, f"{path}[]." if many else f"{path}.", rows, select)


def _toml(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, dict):
        return "{}" if not value else str(value)
    return repr(value)


def type_name(annotation: Any, metadata: Sequence[Any] = ()) -> str:
    """A short name of a field's type for the key table (``expression``, ``list of string``)."""
    import types
    import typing

    from pydantic.functional_validators import PlainValidator

    from .matrices import normalize_matrix_spec
    from .models import _check_animation_flag, _check_bound, _check_expr
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        return type_name(args[0], [*args[1:], *metadata])
    special = {_check_expr: "expression", _check_bound: "number or expression",
               normalize_matrix_spec: "matrix",
               _check_animation_flag: "false"}
    for meta in metadata:
        if isinstance(meta, PlainValidator) and meta.func in special:
            return special[meta.func]
    if origin in (typing.Union, types.UnionType):
        names = [type_name(a) for a in args if a is not type(None)]
        return " or ".join(names)
    if origin is typing.Literal:
        return " or ".join(f'"{a}"' for a in args)
    if origin is list:
        inner = type_name(args[0])
        return "array of tables" if inner == "table" else f"list of {inner}"
    if origin is dict:
        return f"table of {type_name(args[1])}"
    if origin is tuple:
        return "[" + ", ".join(type_name(a) for a in args) + "]"
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return "table"
    return {bool: "bool", int: "integer", float: "number", str: "string"}.get(
        annotation, getattr(annotation, "__name__", str(annotation)))
