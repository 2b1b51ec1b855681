"""``mpdopt schema``: the JSON Schema of the problem file, from the models."""

from __future__ import annotations

from ..launch import loading


def schema_text() -> str:
    """The JSON Schema of the problem file, as ``mpdopt schema`` prints it."""
    import json

    from ..spec import problem_json_schema  # pydantic and the models: imported to run
    return json.dumps(problem_json_schema(), indent=2) + "\n"


def schema_command() -> None:
    """Print the JSON Schema of the problem file.

    Example: mpdopt schema > problem.schema.json
    """
    with loading():
        from .. import spec  # noqa: F401 - the models, loaded before the schema is built
    print(schema_text(), end="")
