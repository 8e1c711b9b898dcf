"""Library errors in the command line's words: each :class:`fastv2c.errors.Hint` an exception
records becomes the flags of the command (``overwrite=True`` -> ``--overwrite``, ``dataset='nyu'``
-> ``--dataset nyu``, ``preprocess(..., overwrite=True)`` -> ```fastv2c preprocess --overwrite```).

A flag is the argument's name with dashes (``allow_fold_mismatch`` -> ``--allow-fold-mismatch``),
used only where that command has it: a hint the command cannot spell keeps its Python words, so the
message stays true.
"""

from __future__ import annotations

from typing import Callable

from fastv2c.errors import Hint, hints_of

#: ``options_of(command)``: every option string of that command's parser, None for no such command.
OptionsOf = Callable[[str], "set[str] | None"]


def in_flags(exc: BaseException, command: str, options_of: OptionsOf) -> str:
    """``str(exc)`` with every hint it records spelled as flags of ``command`` (or of the hint's job)."""
    text = str(exc)
    for hint in hints_of(exc):
        flags = as_flags(hint, command, options_of)
        if flags is not None:
            text = text.replace(str(hint), flags)
    return text


def as_flags(hint: Hint, command: str, options_of: OptionsOf) -> str | None:
    """``hint`` as the command line writes it, or None where a flag it needs does not exist."""
    options = options_of(hint.job or command)
    if options is None:
        return None
    words = []
    for name in hint.names:
        words.append(_flag(name))
    for name, value in hint.values.items():
        if value is False or value is None:  # no flag says "off" for these
            return None
        words.append(_flag(name) if value is True else f"{_flag(name)} {value}")
    if any(word.split(" ")[0] not in options for word in words):
        return None
    if hint.job is None:
        return " ".join(words)
    return "`" + " ".join(["fastv2c", hint.job, *words]) + "`"


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


__all__ = ["as_flags", "in_flags"]
