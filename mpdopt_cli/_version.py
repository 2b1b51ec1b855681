"""The version of mpdopt, in a module of its own that imports nothing.

``mpdopt --version``, the package's ``__version__`` and the key of the
generated code (:func:`mpdopt_cli.symbolic.compile.model_key`) read it.  It is
written here rather than read from the installed distribution's metadata:
``importlib.metadata`` costs more to import than the whole of ``mpdopt
--help`` needs otherwise, and a source tree that is not installed has no
metadata.  ``pyproject.toml`` takes the distribution's version from here
(``[tool.setuptools.dynamic]``), so there is one place to change it.
"""

__version__ = "0.1.0"
