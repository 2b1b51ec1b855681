"""The stagewise Newton method (``method = "ddp"``), in one folder.

* :mod:`.method`: the method (:class:`~.method.StagewiseNewton`, an entry of
  :data:`mpdopt_cli.optimize.METHODS` run by the one loop of
  :mod:`mpdopt_cli.optimize.base`), its inertia schedule and its duration step;
* :mod:`.kernels`: the compiled stage kernels it consumes
  (:class:`~.kernels.Stagewise`: stage data, Riccati pass, feedback rollout),
  which a backend builds for it (:meth:`mpdopt_cli.backends.base.Backend.stagewise`;
  the tape backend's interpreted ones subclass it);
* :mod:`.stage_templates`: the templates of those kernels;
* :mod:`.riccati`: the Riccati recursion (compiled once per size, or generic).

The method imports no kernel module: it takes the kernels its layout's
backend builds, so a solve's data flows down (spec, symbolic model, backend,
method).
"""

# The registry that holds the method imports :mod:`.method` itself, after the
# loop it runs on (mpdopt_cli.optimize.base): loaded first, so that importing
# this folder's modules directly never meets the registry half-initialised.
from .. import optimize  # noqa: E402,F401
