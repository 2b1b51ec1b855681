"""The cache never stops a command: damaged entries are rebuilt, an unusable
folder means compiling in memory with one notice on stderr.

numba keeps its cache state per process (a function's index is read when it
is first compiled), so every fault of the on-disk numba files is observed in
a fresh interpreter: ``_solve`` runs a small solve on the compiled backend in
a subprocess with the environment of the fault.  The tests run as any user,
root included, so an unwritable folder is made the way that holds for root
too: a regular file where a folder should be (``mkdir`` then fails for
everyone, as it does for a read-only or a full disk).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: A solve of a 10-step LQ problem on the compiled backend; prints J and
#: whether the generated module was written in this run.
_SCRIPT = r"""
import json, sys
from mpdopt_cli import solve
from mpdopt_cli.api import prepare
from mpdopt_cli.spec import problem_from_dict
problem = problem_from_dict({
    "name": "cache-fault", "states": ["x", "v"], "controls": ["u"],
    "initial": {"x": 1.0, "v": 0.0},
    "phases": [{"name": "move", "duration": 1.0, "steps": 10,
                "dynamics": {"x": "v", "v": "u - 0.25*x"},
                "cost": {"Qx": [1.0, 1.0], "Qu": 0.1}}],
    "solver": {"method": "lbfgs", "backend": "numba", "max_iter": 50},
})
prep = prepare(problem)
res = solve(prep)
print(json.dumps({"J": res.cost, "cold": bool(prep.backend.cold), "status": res.status}))
"""


def _env(**overrides: str | None) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("MPDOPT_CACHE_DIR", "XDG_CACHE_HOME", "NUMBA_CACHE_DIR")}
    for key, value in overrides.items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = value
    return env


def _solve(env: dict, cwd: Path) -> tuple[dict, str]:
    """(the script's JSON, its stderr) in a fresh interpreter."""
    proc = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def _notices(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("mpdopt: warning: the cache")]


@pytest.fixture(scope="module")
def populated(tmp_path_factory):
    """A cache folder filled by one clean solve, and that solve's result."""
    cache = tmp_path_factory.mktemp("cache") / "mpdopt"
    out, err = _solve(_env(MPDOPT_CACHE_DIR=str(cache)), cache.parent)
    assert out["status"] == 0 and out["cold"]
    assert not _notices(err)
    assert list(cache.glob("**/*.nbi")) and list(cache.glob("**/*.nbc"))
    return cache, out


def test_damaged_entries_are_discarded_and_rebuilt(populated, tmp_path):
    filled, reference = populated
    cache = tmp_path / "mpdopt"
    # A copy of the fixture's folder, which this module's one clean run filled
    # from empty: every file in it is one the next run reads (the generated
    # modules' machine code is kept relative to the folder, so it moves with it).
    shutil.copytree(filled, cache)
    out, err = _solve(_env(MPDOPT_CACHE_DIR=str(cache)), tmp_path)
    assert out["J"] == reference["J"] and not out["cold"] and not _notices(err)
    index = sorted(cache.glob("**/*.nbi"))
    data = sorted(cache.glob("**/*.nbc"))
    documents = sorted(cache.glob("model_*.json"))
    modules = sorted(cache.glob("mpdopt_gen_*.py"))
    assert index and data and documents and modules
    for path in index:  # truncated numba index files
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    for i, path in enumerate(data):  # random numba data files
        path.write_bytes(os.urandom(64 + i))
    # a model document that is valid JSON with the expected keys but wrong code
    documents[0].write_text(json.dumps({"numpy": ["def rhs_0(:"], "numba": ["garbage("]}))
    modules[0].write_bytes(b"\xff\xfe def (((\n")  # not UTF-8, not Python
    out, err = _solve(_env(MPDOPT_CACHE_DIR=str(cache)), tmp_path)
    assert out["J"] == reference["J"]
    assert out["cold"]  # the module was written again
    assert not _notices(err), err
    # every damaged file was replaced by a good one: the next run reads them all
    assert all(p.read_bytes().startswith(b"mpdopt-numba-cache") for p in cache.glob("**/*.nb?"))
    assert json.loads(documents[0].read_text().partition("\n")[2])["numpy"][0] != "def rhs_0(:"
    out, err = _solve(_env(MPDOPT_CACHE_DIR=str(cache)), tmp_path)
    assert out["J"] == reference["J"] and not out["cold"] and not _notices(err)


def test_cache_folder_that_is_a_file_compiles_in_memory(populated, tmp_path):
    _, reference = populated
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache folder should be")
    out, err = _solve(_env(MPDOPT_CACHE_DIR=str(blocker)), tmp_path)
    assert out["J"] == reference["J"] and out["status"] == 0
    assert len(_notices(err)) == 1, err
    assert blocker.read_text() == "a file where the cache folder should be"


def test_unwritable_home_and_install_folder(populated, tmp_path):
    """HOME unusable (no MPDOPT_CACHE_DIR), and a package folder numba cannot
    write beside (a read-only install): importing the command line, ``schema``
    and a solve all work, with one notice."""
    _, reference = populated
    blocker = tmp_path / "home-is-a-file"
    blocker.write_text("")
    package = tmp_path / "site"
    shutil.copytree(ROOT / "mpdopt_cli", package / "mpdopt_cli",
                    ignore=shutil.ignore_patterns("__pycache__"))
    for folder in (package / "mpdopt_cli").rglob("*"):
        if folder.is_dir():  # numba's in-tree cache location cannot be created
            (folder / "__pycache__").write_text("")
    env = _env(HOME=str(blocker / "home"), MPDOPT_CACHE_DIR=None, XDG_CACHE_HOME=None,
               PYTHONPATH=str(package), PYTHONDONTWRITEBYTECODE="1")
    proc = subprocess.run([sys.executable, "-c",
                           "import mpdopt_cli, sys; from mpdopt_cli.cli import app; "
                           "assert mpdopt_cli.__file__.startswith(sys.argv[1]); "
                           "app(['schema'])", str(package)],
                          env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout)["type"] == "object"
    assert not _notices(proc.stderr)  # schema compiles nothing: the cache is never touched
    out, err = _solve(env, tmp_path)
    assert out["J"] == reference["J"] and out["status"] == 0
    assert len(_notices(err)) == 1, err


def test_full_disk_for_a_new_model_compiles_in_memory(tmp_path, monkeypatch, capsys):
    """In process: every write fails with ENOSPC; a model never seen before
    still compiles (in memory) and solves, and the notice comes once."""
    from mpdopt_cli import cache
    from mpdopt_cli.api import prepare, solve
    from mpdopt_cli.spec import problem_from_dict

    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path / "full"))

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    # every atomic write ends in os.replace: ours, and numba's for its own files
    monkeypatch.setattr(cache.os, "replace", full)
    # a coefficient no other test uses: a new model key, so nothing is cached
    problem = problem_from_dict({
        "name": "full-disk", "states": ["x"], "controls": ["u"], "initial": {"x": 1.0},
        "phases": [{"name": "p", "duration": 1.0, "steps": 8,
                    "dynamics": {"x": "-0.7371913*x + u"}, "cost": {"Qx": 1.0, "Qu": 1.0}}],
        "solver": {"method": "lbfgs", "backend": "numba", "max_iter": 50}})
    prep = prepare(problem)
    res = solve(prep)
    ref = solve(prepare(problem, backend="numpy"))
    assert res.success and res.cost == pytest.approx(ref.cost, rel=1e-12)
    assert not list((tmp_path / "full").glob("**/*.py"))  # nothing half-written
    assert not list((tmp_path / "full").glob("**/*.tmp"))
    err = capsys.readouterr().err
    assert len(_notices(err)) == 1, err


def test_documents_carry_a_digest(tmp_path, monkeypatch):
    from mpdopt_cli import cache

    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path))
    cache.write_json("doc.json", {"a": [1, 2]})
    assert cache.read_json("doc.json") == {"a": [1, 2]}
    path = tmp_path / "doc.json"
    path.write_text(path.read_text().replace("[1, 2]", "[1, 3]"))  # edited: digest fails
    assert cache.read_json("doc.json") is None
    assert not path.exists()  # discarded, to be built again
    path.write_text('{"a": [1, 2]}')  # no digest (another writer)
    assert cache.read_json("doc.json") is None
