"""Error messages that name the arguments which get past them, so each caller reads its own words.

A library message speaks Python ("store S already exists; pass overwrite=True to rebuild it"); the
command line speaks flags ("... pass --overwrite to rebuild it"). A :class:`Hint` is that part of a
message: ``str(hint)`` is its Python spelling, which the message contains, and :func:`with_hints`
records the hints on the exception, so that :mod:`fastv2c.cli` can put the command's own flags in
their place. Code that catches the exception reads a complete message either way.
"""

from __future__ import annotations

from typing import TypeVar

E = TypeVar("E", bound=BaseException)


class Unavailable(RuntimeError):
    """Something the job needs outside the program is not there or went away: a camera that is not
    connected or stopped delivering frames, no display for a window. The command line reports it in
    one line, as it does bad input."""


class Hint:
    """Arguments that a message names; ``str(hint)`` spells them as Python does.

    Args:
        *names: arguments named without a value: ``Hint("results_out")`` is ``results_out``.
        job: the job they belong to when it is not the call that raised (the library function and
            the command of that name): ``Hint(job="preprocess", overwrite=True)`` is
            ``preprocess(..., overwrite=True)``.
        **values: arguments with the value that gets past the refusal: ``Hint(overwrite=True)``
            is ``overwrite=True``, ``Hint(dataset="nyu")`` is ``dataset='nyu'``.
    """

    def __init__(self, *names: str, job: str | None = None, **values):
        self.names, self.job, self.values = tuple(names), job, dict(values)

    def __str__(self) -> str:
        if self.job is None:
            return ", ".join([*self.names, *(f"{k}={v!r}" for k, v in self.values.items())])
        named = [*(f"{k}=..." for k in self.names), *(f"{k}={v!r}" for k, v in self.values.items())]
        return f"{self.job}({', '.join(['...', *named])})"

    def __repr__(self) -> str:
        return f"Hint({str(self)!r})"


def with_hints(exc: E, *hints: Hint) -> E:
    """``exc``, whose message spells each of ``hints``, with them recorded as ``exc.hints``."""
    exc.hints = tuple(hints)
    return exc


def hints_of(exc: BaseException) -> tuple[Hint, ...]:
    """The hints :func:`with_hints` recorded on ``exc`` (none for any other exception)."""
    return tuple(h for h in getattr(exc, "hints", ()) if isinstance(h, Hint))


__all__ = ["Hint", "hints_of", "with_hints"]
