"""Closed-loop model predictive control: ``mpdopt mpc FILE``.

>>> from mpdopt_cli.mpc import run_mpc, write_mpc_results
>>> result = run_mpc("problems/cartpole-mpc.toml")
>>> write_mpc_results(result, "results/cartpole-mpc")

:mod:`.plant` simulates the true system, :mod:`.controller` re-plans every
sample, :mod:`.loop` closes the loop and replays the first plan open loop,
:mod:`.report` writes the results folder (docs/format.md §8).
"""

from .loop import run_mpc
from .result import MpcResult


def write_mpc_results(result, folder, **kwargs):
    """Write the results folder of a closed loop (see :mod:`.report`)."""
    from .report import write_mpc_results as _write
    return _write(result, folder, **kwargs)


__all__ = ["run_mpc", "write_mpc_results", "MpcResult"]
