"""The default method on a user's variant of an example: the least J found.

Reference: CasADi + Ipopt on the same discrete problem (multiple shooting
from the same start, ``bench/robustness.py``), its J evaluated by mpdopt at
Ipopt's controls: 404.814343 on the variant below, where L-BFGS ends at
478.30 and the default's two continuation paths at 756.43 and 1991.97.
"""

import importlib.util
from pathlib import Path

import pytest

from mpdopt_cli import prepare, solve
from mpdopt_cli.api import _disagree
from mpdopt_cli.spec.load import problem_from_dict, read_file

ROOT = Path(__file__).resolve().parents[2]


def _variant(name: str, index: int, seed: int = 0):
    spec = importlib.util.spec_from_file_location("mpdopt_bench_robustness",
                                                  ROOT / "bench" / "robustness.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    path = ROOT / "problems" / f"{name}.toml"
    data, _ = study.variant(read_file(path), name, index, seed)
    return problem_from_dict(data, file=path)


def test_paths_disagree_beyond_one_minimum():
    assert not _disagree(42.507623, 42.507623 * (1 + 5e-7))
    assert _disagree(756.429175, 1991.9689)
    assert not _disagree(1e-9, 2e-9)  # absolute below |J| = 1
    assert not _disagree(1.0, float("inf"))  # a failed path is not another minimum


@pytest.mark.slow
def test_liftoff_variant_reaches_ipopts_minimum():
    # g=24.4, rw=0.179, Mw=0.73, Jw=3.2e-4, Mp=0.434, L=0.157, k=0.287, R=4.19,
    # point weights 3.2e4 and 9.7e6: the two continuation paths end in two
    # different local minima (756.43, 1991.97), the gentler third one where
    # Ipopt does.
    prep = prepare(_variant("rover-upright-liftoff", 0), backend="numba")
    res = solve(prep)
    assert res.success, res.message
    assert res.method == "ddp"
    assert res.cost <= 404.814343 * (1 + 1e-6), res.message


@pytest.mark.slow
def test_liftoff_variant_held_durations_do_not_stop_ddp():
    # g=3.75, rw=0.0394, Mw=1.06, Jw=5.1e-4, Mp=0.276, L=0.126, k=0.303, R=3,
    # point weights 5.1e3 and 2.3e3; one stage at 1e-4 leaves both durations
    # at their bounds (T1 = 2.5, T2 = 0.5), where the duration step is
    # round-off: ddp ended there with "line search failed" at J 2.4e5.
    # Reference: L-BFGS from the same start, J = 38.0459079 (3090 iterations).
    prep = prepare(_variant("rover-upright-liftoff", 2), backend="numba")
    res = solve(prep, method="ddp", continuation=[1e-4])
    assert res.success, res.message
    assert res.cost <= 38.0459079 * (1 + 1e-6), res.message
