"""The on-disk cache of generated code (``MPDOPT_CACHE_DIR`` moves it).

Two things live there, both keyed by a hash of what produced them: the
generated source of a symbolic model (so a second solve of the same model
skips differentiation and common-subexpression elimination) and the
modules of the compiled backend, with numba's machine code in ``numba/``
(:mod:`mpdopt_cli.backends._numba_env`).

The cache only ever saves time; it never stops a command.  One recovery
path serves every fault:

* a damaged entry (truncated, random bytes, edited by hand, not ours) fails
  its check on reading, is discarded and is built again: each JSON document
  carries a SHA-256 digest of its text, a generated module is compared with
  the source it should hold, numba's files carry their own digest;
* a folder that cannot be written (read-only, full, a file in its place)
  means working in memory: documents are not kept, modules are executed from
  their source, numba compiles without a cache, and :func:`unusable` prints
  one notice on stderr for the process (not a Python warning, which a test
  run with warnings as errors would turn into a failure).
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import sys
import threading
import types
from pathlib import Path

#: First line of a cached JSON document, before the digest of the rest.
_JSON_HEADER = "mpdopt-cache 1 "

#: Folders already reported unusable in this process (one notice each).
_NOTICED: set[str] = set()
_LOCK = threading.Lock()


def cache_dir() -> Path:
    """The cache folder: ``MPDOPT_CACHE_DIR``, else ``~/.cache/mpdopt``."""
    env = os.environ.get("MPDOPT_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME")
    if not base:
        try:
            base = str(Path.home() / ".cache")
        except RuntimeError:  # no home folder to be found
            base = ".cache"
    return Path(base) / "mpdopt"


def unusable(reason: str) -> None:
    """Note that the cache folder cannot be used: one line on stderr per folder.

    Parameters
    ----------
    reason : str
        What failed (an OS error's text).
    """
    folder = str(cache_dir())
    with _LOCK:
        if folder in _NOTICED:
            return
        _NOTICED.add(folder)
    try:
        print(f"mpdopt: warning: the cache folder {folder} cannot be used ({reason}); "
              "compiling in memory, so this run starts slower", file=sys.stderr, flush=True)
    except (OSError, ValueError):  # no stderr to write to
        pass


def _discard(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass  # a read-only folder: it fails its check again next time


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def read_json(name: str) -> dict | None:
    """A cached JSON document, or None when absent or damaged (then discarded)."""
    path = cache_dir() / name
    try:
        raw = path.read_bytes()
    except OSError:
        return None
    try:
        head, _, body = raw.decode("utf-8").partition("\n")
        if head != _JSON_HEADER + _digest(body):
            raise ValueError("digest")
        data = json.loads(body)
        if not isinstance(data, dict):
            raise ValueError("not a document")
    except (UnicodeDecodeError, ValueError, RecursionError):
        _discard(path)
        return None
    return data


def write_json(name: str, data: dict) -> None:
    """Write atomically (a concurrent solve never reads half a file)."""
    body = json.dumps(data)
    write_text(name, f"{_JSON_HEADER}{_digest(body)}\n{body}")


def write_text(name: str, text: str) -> Path | None:
    """Write a text file atomically into the cache folder.

    Returns
    -------
    Path or None
        Its path, or None when the folder cannot be written (noticed once,
        see :func:`unusable`).
    """
    folder = cache_dir()
    path = folder / name
    tmp = folder / f".{name}.{os.getpid()}-{threading.get_ident()}.tmp"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        _discard(tmp)
        unusable(f"{type(exc).__name__}: {exc.strerror or exc}")
        return None
    return path


def import_source(name: str, source: str):
    """Import generated ``source`` as module ``name`` from the cache folder.

    The file is written when missing or different (damaged included), so
    numba's cache beside it applies; a module already imported in this
    process is reused.  Where the file cannot be written the module is
    executed from ``source`` in memory (numba then compiles without a cache).

    Returns
    -------
    module, bool
        The module and whether its file was written now (a cold compile).
    """
    path = cache_dir() / f"{name}.py"
    try:
        cold = path.read_bytes() != source.encode("utf-8")
    except OSError:
        cold = True
    if cold:
        path = write_text(f"{name}.py", source)
    if name in sys.modules:
        return sys.modules[name], cold
    if path is None:
        module = types.ModuleType(name)
        module.__file__ = f"<mpdopt generated {name}>"
        code = compile(source, module.__file__, "exec")
        sys.modules[name] = module
        try:
            exec(code, module.__dict__)  # safe: our own generated source, not a file's text
        except BaseException:
            del sys.modules[name]
            raise
        return module, cold
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module, cold
