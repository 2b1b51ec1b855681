"""Ctrl-C at any moment of start-up is one line and exit 130, never a traceback."""

import subprocess
import sys
import textwrap

# Ctrl-C arrives while the command line's heavy imports run: an import hook
# raises KeyboardInterrupt when numpy is first imported, as the signal would.
INTERRUPT_ON_IMPORT = textwrap.dedent("""
    import sys
    class Interrupt:
        def find_spec(self, name, path=None, target=None):
            if name == "numpy":
                raise KeyboardInterrupt
    sys.meta_path.insert(0, Interrupt())
    sys.argv = ["mpdopt", "check", "x.toml"]  # help no longer imports numpy; check does
    from mpdopt_cli.launch import main
    main()
""")


def test_ctrl_c_during_start_up_is_one_line_and_exit_130():
    proc = subprocess.run([sys.executable, "-c", INTERRUPT_ON_IMPORT], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 130, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip() == "mpdopt: interrupted"


def test_importing_the_package_loads_no_numeric_library():
    code = ("import sys, mpdopt_cli; "
            "print(sorted(m for m in ('numpy', 'scipy', 'sympy', 'numba', 'matplotlib') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"
    code = ("import mpdopt_cli; print(mpdopt_cli.ProblemError.__name__, "
            "mpdopt_cli.solve.__name__, mpdopt_cli.__version__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.split()[:2] == ["ProblemError", "solve"] and out.split()[2][0].isdigit()
