"""numba with mpdopt's cache: compiled code that never stops a command.

Every compiled function of mpdopt, in the package (:mod:`.riccati`, the
L-BFGS two-loop recursion) and in the generated modules, is decorated with
:func:`njit` from here instead of numba's own.  With ``cache=True`` it keeps
the machine code under ``<cache folder>/numba`` (:func:`mpdopt_cli.cache.cache_dir`),
a place fixed by mpdopt's cache folder alone: numba's own search (beside the
source, then ``~/.cache``) fails with "no locator available" where the
install folder and ``HOME`` are read-only, at import time, so every command
would stop.  The files are also made safe to read back:

* each index and data file carries a SHA-256 digest of what follows it; a
  file that is truncated, random or written by anything else fails the
  check and counts as absent (numba would unpickle it, or hand LLVM a damaged
  object file, which can abort the process), so the function is compiled
  again and its files replaced;
* any other error while loading an entry is a miss, and one while saving it
  turns caching off for that function (a full disk);
* where no cache folder can be used (read-only, full, a file), the function
  is compiled in memory, and :func:`mpdopt_cli.cache.unusable` prints one
  notice for the process.

The error model of the kernels is numpy's (``error_model="numpy"`` in their
decorators): a division by zero gives inf or NaN, which the sweeps' finiteness
checks turn into a solver failure naming the phase and time, instead of a
``ZeroDivisionError`` out of compiled code.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import threading

import numba

from ..cache import cache_dir, unusable

try:  # numba's cache machinery (numba.core.caching, stable since 0.49)
    from numba.core.caching import (CompileResultCacheImpl, FunctionCache,
                                    IndexDataCacheFile, NullCache)
except ImportError:  # pragma: no cover - another numba layout: compile in memory
    FunctionCache = None

#: Header of every cache file written here, before the digest of the rest.
_MAGIC = b"mpdopt-numba-cache 1\n"


class _Damaged(OSError):
    """A cache file whose digest does not match: read as absent."""


def _seal(payload: bytes) -> bytes:
    return _MAGIC + hashlib.sha256(payload).digest() + payload


def _unseal(blob: bytes) -> bytes:
    """The payload of a sealed file; :class:`_Damaged` if it is not intact."""
    head = len(_MAGIC)
    payload = blob[head + 32:]
    if blob[:head] != _MAGIC or blob[head:head + 32] != hashlib.sha256(payload).digest():
        raise _Damaged("damaged cache file")
    return payload


@functools.lru_cache(maxsize=None)
def _source_digest(path: str, mtime_ns: int, size: int) -> bytes:
    """The digest of a source file (its time stamp and size in the key, so a
    file changed while the process runs is read again)."""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).digest()


if FunctionCache is not None:
    class _Locator:
        """numba's cache folder for one function: ``<cache folder>/numba/<source dir>``.

        Duck-typed to numba's ``_CacheLocator``; it is used alone, so
        numba never searches elsewhere.
        """

        def __init__(self, py_func, py_file: str) -> None:
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            source_dir = os.path.dirname(os.path.abspath(py_file))
            folder = cache_dir()
            if source_dir == os.path.abspath(folder):
                sub = "generated"  # the modules beside it: the folder moves as a whole
            else:  # a package folder (one per installed copy)
                digest = hashlib.sha1(source_dir.encode()).hexdigest()
                sub = f"{os.path.basename(source_dir)}_{digest}"
            self._cache_path = str(folder / "numba" / sub)

        def ensure_cache_path(self) -> None:
            os.makedirs(self._cache_path, exist_ok=True)
            probe = os.path.join(self._cache_path,
                                 f".probe-{os.getpid()}-{threading.get_ident()}")
            with open(probe, "wb"):
                pass
            os.unlink(probe)

        def get_cache_path(self) -> str:
            return self._cache_path

        def get_source_stamp(self):
            st = os.stat(self._py_file)
            return _source_digest(self._py_file, st.st_mtime_ns, st.st_size)

        def get_disambiguator(self) -> str:
            return str(self._lineno)

        @classmethod
        def from_function(cls, py_func, py_file: str):
            if not os.path.exists(py_file):  # a module compiled in memory
                return None
            self = cls(py_func, py_file)
            try:
                self.ensure_cache_path()
            except OSError as exc:
                unusable(f"{type(exc).__name__}: {exc}")
                return None
            return self

    class _Impl(CompileResultCacheImpl):
        _locator_classes = [_Locator]

    class _SealedFiles(IndexDataCacheFile):
        """numba's index and data files, each sealed with its digest."""

        def _load_index(self):
            try:
                with open(self._index_path, "rb") as f:
                    blob = f.read()
            except FileNotFoundError:
                return {}
            try:
                version, stamp, overloads = pickle.loads(_unseal(blob))
            except Exception:  # damaged or foreign: start a new index
                return {}
            if version != self._version or stamp != self._source_stamp:
                return {}
            return overloads if isinstance(overloads, dict) else {}

        def _save_index(self, overloads):
            payload = self._dump((self._version, self._source_stamp, overloads))
            with self._open_for_write(self._index_path) as f:
                f.write(_seal(payload))

        def _load_data(self, name):
            with open(self._data_path(name), "rb") as f:
                blob = f.read()
            return pickle.loads(_unseal(blob))  # _Damaged is an OSError: a miss

        def _save_data(self, name, data):
            payload = self._dump(data)
            with self._open_for_write(self._data_path(name)) as f:
                f.write(_seal(payload))

    class _SealedCache(FunctionCache):
        """numba's per-function cache on :class:`_Locator` and sealed files;
        a failure to load is a miss and a failure to save turns it off."""

        _impl_class = _Impl

        def __init__(self, py_func) -> None:
            super().__init__(py_func)
            self._cache_file = _SealedFiles(cache_path=self._cache_path,
                                            filename_base=self._impl.filename_base,
                                            source_stamp=self._impl.locator.get_source_stamp())

        def load_overload(self, sig, target_context):
            try:
                return super().load_overload(sig, target_context)
            except Exception:  # whatever is wrong with the entry, compiling replaces it
                return None

        def save_overload(self, sig, data):
            try:
                super().save_overload(sig, data)
            except Exception as exc:
                self.disable()
                unusable(f"{type(exc).__name__}: {exc}")


    class _LazyCache:
        """The sealed cache, built at the function's first compile.

        Not at import: the cache folder is then the one in force when the
        code is needed (``MPDOPT_CACHE_DIR`` may change after the import), and
        a command that compiles nothing (``schema``) never touches it.
        """

        def __init__(self, py_func) -> None:
            self._py_func = py_func
            self._cache = None

        def _get(self):
            if self._cache is None:
                try:
                    self._cache = _SealedCache(self._py_func)
                except (RuntimeError, OSError):  # no usable folder, or a module in memory
                    self._cache = NullCache()
            return self._cache

        @property
        def cache_path(self):
            return self._get().cache_path

        def load_overload(self, sig, target_context):
            return self._get().load_overload(sig, target_context)

        def save_overload(self, sig, data):
            self._get().save_overload(sig, data)

        def enable(self):
            self._get().enable()

        def disable(self):
            self._get().disable()

        def flush(self):
            self._get().flush()


def _enable_cache(dispatcher) -> None:
    """Give ``dispatcher`` the sealed on-disk cache (used from its first compile)."""
    if FunctionCache is not None:
        dispatcher._cache = _LazyCache(dispatcher.py_func)


def njit(*args, cache: bool = False, inner: bool = False, **options):
    """``numba.njit`` with mpdopt's cache for ``cache=True`` (see the module).

    Used as ``@njit`` or ``@njit(cache=True, error_model="numpy", ...)``;
    the other options go to numba unchanged.

    ``inner=True`` marks a function that only compiled code calls (a phase
    function, a kernel of a sweep): numba then builds no CPython wrapper for
    it (``no_cpython_wrapper``), which is about a sixth of a cold compile of
    the generated modules (bench/compile_time.md) and changes nothing in the
    machine code its callers run.  Calling such a function from Python
    raises numba's ``TypeError``.
    """
    if inner:
        options["no_cpython_wrapper"] = True

    def decorate(func):
        dispatcher = numba.njit(**options)(func)
        if cache:
            _enable_cache(dispatcher)
        return dispatcher

    if args:
        if len(args) == 1 and callable(args[0]) and not options:
            return decorate(args[0])
        raise TypeError("njit: signatures are not supported here")
    return decorate


__all__ = ["njit"]
