import os
from pathlib import Path

import pytest

# No detached compiles after solves on the tape: the test processes use the cores.
os.environ.setdefault("MPDOPT_BACKGROUND_COMPILE", "0")
# Keep generated code of the test runs out of the user's cache folder.
os.environ.setdefault("MPDOPT_CACHE_DIR", str(Path(__file__).resolve().parent.parent
                                              / ".venv" / "mpdopt-cache"))


#: Tests that read the examples' solves made beside the session: run last,
#: so the solves have the whole session to run in.
_LAST = ("test_example_solves_and_reintegrates", "test_row_is_what_the_example_gives")


def pytest_collection_modifyitems(session, config, items):
    items[:] = ([item for item in items if getattr(item, "originalname", None) not in _LAST]
                + [item for item in items if getattr(item, "originalname", None) in _LAST])
    if config.pluginmanager.hasplugin("xdist"):
        _group_for_workers(items)


def _group_for_workers(items) -> None:
    """Which tests share a worker under ``pytest -n N --dist loadgroup``.

    A test module is one unit, so its module-scoped fixtures (a compiled
    model) are built once. An example's end-to-end solve and the tests that
    read its results folder (:data:`_LAST`) are one unit per example: they
    run on one worker, the solve first, and the examples spread over the
    workers.
    """
    for item in items:
        if getattr(item, "originalname", None) in _LAST:
            name = "example-" + Path(item.callspec.params["path"]).stem
        else:
            name = item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(name))


def pytest_collection_finish(session):
    """Start the example solves of tests/e2e/test_examples.py beside the session.

    A session in one process runs its tests on one core; the end-to-end
    solves of the examples (subprocesses, each compiling its own kernels)
    run on the other meanwhile, one at a time, and each example's test, at
    the end of the session, checks the run it made. Under pytest-xdist
    (``make test``) the workers already use every core, and each example's
    test solves it.
    """
    if session.config.option.collectonly or not session.items:
        return
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # the workers use the cores: each example's test solves it itself
        return
    for module in {item.module for item in session.items if hasattr(item, "module")}:
        start = getattr(module, "start_in_background", None)
        if start is not None:
            start(session.items, session.config._tmp_path_factory.getbasetemp())
            _STARTED.append(module)


def pytest_sessionfinish(session):
    """No solve outlives the session (an interrupted or ``-x`` run)."""
    for module in _STARTED:
        module.stop_background()


#: Test modules whose background work was started (see pytest_collection_finish).
_STARTED: list = []
