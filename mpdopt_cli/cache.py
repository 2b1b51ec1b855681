"""The on-disk cache of generated code (``MPDOPT_CACHE_DIR`` moves it).

Two things live there, both keyed by a hash of what produced them: the
generated source of a symbolic model (so a second solve of the same model
skips differentiation and common-subexpression elimination) and the
modules of the compiled backend (with numba's own cache beside them).
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path


def cache_dir() -> Path:
    """The cache folder: ``MPDOPT_CACHE_DIR``, else ``~/.cache/mpdopt``."""
    env = os.environ.get("MPDOPT_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mpdopt"


def read_json(name: str) -> dict | None:
    """A cached JSON document, or None when absent or unreadable."""
    path = cache_dir() / name
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_json(name: str, data: dict) -> None:
    """Write atomically (a concurrent solve never reads half a file)."""
    folder = cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f"{name}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(data))
        os.replace(tmp, folder / name)
    except OSError:
        pass  # a read-only cache only costs the time to generate again


def write_text(name: str, text: str) -> Path:
    """Write a text file atomically into the cache folder; return its path."""
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    tmp = folder / f"{name}.{os.getpid()}.tmp"
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def import_source(name: str, source: str):
    """Import generated ``source`` as module ``name`` from the cache folder.

    The file is written when missing or different (so numba's cache beside
    it applies); a module already imported in this process is reused.

    Returns
    -------
    module, bool
        The module and whether its file was written now (a cold compile).
    """
    path = cache_dir() / f"{name}.py"
    cold = not path.exists() or path.read_text() != source
    if cold:
        path = write_text(f"{name}.py", source)
    if name in sys.modules:
        return sys.modules[name], cold
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    sys.modules[name] = module
    return module, cold
