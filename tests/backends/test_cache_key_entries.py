"""The cache's own rules, in process: where it is, what a damaged entry
becomes, and how a generated module is imported from it.

The solves through a damaged or unusable cache are in test_cache_faults.py;
these are the functions of :mod:`mpdopt_cli.cache` alone, with a folder of
each test's own (nothing here imports numba).
"""

from __future__ import annotations

import sys
import uuid
from pathlib import Path

import pytest

from mpdopt_cli import cache


@pytest.fixture()
def folder(tmp_path, monkeypatch):
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture()
def module_name():
    name = f"mpdopt_test_{uuid.uuid4().hex}"
    yield name
    sys.modules.pop(name, None)


def test_the_folder_is_the_variable_else_xdg_else_home(tmp_path, monkeypatch):
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(tmp_path / "a"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir() == tmp_path / "a"
    monkeypatch.delenv("MPDOPT_CACHE_DIR")
    assert cache.cache_dir() == tmp_path / "xdg" / "mpdopt"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache.cache_dir() == tmp_path / "home" / ".cache" / "mpdopt"


@pytest.mark.parametrize("damage", [
    lambda raw: raw[: len(raw) // 2],                    # truncated
    lambda raw: raw.replace(b'"k": 1', b'"k": 2'),        # edited: the digest fails
    lambda raw: b"\x00\xff" * 20,                        # not text
    lambda raw: b"",                                     # empty
], ids=["truncated", "edited", "binary", "empty"])
def test_a_damaged_document_reads_as_absent_and_is_discarded(folder, damage):
    cache.write_json("doc.json", {"k": 1, "v": [1.5, "x"]})
    path = folder / "doc.json"
    assert cache.read_json("doc.json") == {"k": 1, "v": [1.5, "x"]}
    path.write_bytes(damage(path.read_bytes()))
    assert cache.read_json("doc.json") is None
    assert not path.exists()
    cache.write_json("doc.json", {"k": 1})  # rebuilt, and read back
    assert cache.read_json("doc.json") == {"k": 1}


def test_a_document_that_is_not_a_mapping_reads_as_absent(folder):
    cache.write_text("list.json", "")  # the folder exists
    body = "[1, 2]"
    (folder / "list.json").write_text(f"{cache._JSON_HEADER}{cache._digest(body)}\n{body}")
    assert cache.read_json("list.json") is None


def test_a_generated_module_is_written_once_and_rewritten_when_it_differs(folder,
                                                                           module_name):
    source = "VALUE = 3\n"
    module, cold = cache.import_source(module_name, source)
    assert cold and module.VALUE == 3
    path = folder / f"{module_name}.py"
    assert path.read_text() == source and Path(module.__file__) == path
    again, cold = cache.import_source(module_name, source)
    assert again is module and not cold  # the file matches; the module is reused
    path.write_bytes(b"\xff\xfe def (((\n")  # damaged on disk
    sys.modules.pop(module_name)
    rebuilt, cold = cache.import_source(module_name, source)
    assert cold and rebuilt.VALUE == 3 and path.read_text() == source


def test_an_unusable_folder_means_memory_and_one_notice(tmp_path, monkeypatch, capsys,
                                                        module_name):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("MPDOPT_CACHE_DIR", str(blocker))
    assert cache.write_text("x.txt", "text") is None
    cache.write_json("doc.json", {"k": 1})  # silently not kept
    assert cache.read_json("doc.json") is None
    module, cold = cache.import_source(module_name, "VALUE = 4\n")
    assert cold and module.VALUE == 4 and module.__file__.startswith("<mpdopt generated")
    notices = [line for line in capsys.readouterr().err.splitlines()
               if "cannot be used" in line]
    assert len(notices) == 1 and str(blocker) in notices[0]
    assert blocker.read_text() == "not a folder"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]  # nothing half-written


def test_a_module_that_fails_to_run_is_not_left_imported(folder, module_name):
    with pytest.raises(ZeroDivisionError):
        cache.import_source(module_name, "VALUE = 1 / 0\n")
    assert module_name not in sys.modules
