"""Typed errors of mpdopt.

Every error a user can cause by what they wrote is a :class:`ProblemError`
that names the file and the key path it concerns; the command line turns it
into one message and exit code 2.  A solver that cannot go on (a trajectory
that blows up) raises :class:`SolverError`.
"""

from __future__ import annotations

from pathlib import Path


def join_key_path(base: str | None, rel: str | None) -> str:
    """The key path ``rel`` inside ``base``: ``phases[0]`` + ``Q`` is ``phases[0].Q``.

    An index (``[2]``) is appended without a dot; either part may be empty.
    """
    if not rel:
        return base or ""
    if not base:
        return rel
    return base + rel if rel.startswith("[") else f"{base}.{rel}"


def did_you_mean(word: str, choices) -> str:
    """``" (did you mean 'x'?)"`` for the choice closest to ``word``, or ``""``.

    The one suggestion rule of every "unknown name" message (a key, a name in
    an expression, a function, a command-line choice).
    """
    import difflib  # only on the error path
    close = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


class MpdoptError(Exception):
    """Base class of every error mpdopt raises on purpose."""


class ProblemError(MpdoptError, ValueError):
    """Bad input: a problem file, an override or an option.

    Parameters
    ----------
    message : str
        What is wrong and what is allowed, e.g. ``"unknown name 'thetta'
        (did you mean 'theta'?)"``.
    file : str or Path, optional
        The problem file concerned.
    path : str, optional
        The key path inside the file, written like ``phases[1].dynamics.dphi``.
    hint : str, optional
        How to fix it, printed on a second line.
    """

    def __init__(self, message: str, *, file: str | Path | None = None,
                 path: str | None = None, hint: str | None = None) -> None:
        self.message = message
        self.file = str(file) if file is not None else None
        self.path = path
        self.hint = hint
        super().__init__(str(self))

    def with_context(self, *, file: str | Path | None = None,
                     path: str | None = None) -> "ProblemError":
        """Return a copy that fills in a missing file or key path."""
        return ProblemError(self.message, file=self.file or file,
                            path=self.path or path, hint=self.hint)

    def __str__(self) -> str:
        where = []
        if self.file:
            where.append(self.file)
        if self.path:
            where.append(f"`{self.path}`")
        head = ": ".join(where)
        text = f"{head}: {self.message}" if head else self.message
        if self.hint:
            text += f"\n  hint: {self.hint}"
        return text


class SolverError(MpdoptError, RuntimeError):
    """The solver could not continue (for example a non-finite state).

    Parameters
    ----------
    message : str
        What happened, naming the phase and the time where it happened.
    phase : str, optional
        The phase's name.
    time : float, optional
        Time since the start of the horizon, in seconds.
    """

    def __init__(self, message: str, *, phase: str | None = None,
                 time: float | None = None) -> None:
        self.phase = phase
        self.time = time
        super().__init__(message)
