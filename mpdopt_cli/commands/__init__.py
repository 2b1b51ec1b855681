"""One module per command, each declaring its typer function and options.

:mod:`mpdopt_cli.cli` registers them.  A command whose work needs the
numeric stack does it in a private module beside it (``_solve``, ``_check``,
``_mpc``, ``_batch``), imported when the command runs, so that building the
command line loads typer only.
"""
