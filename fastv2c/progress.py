"""How every fastv2c progress bar draws: :func:`bar_options`, the keyword arguments of each ``tqdm(...)``.

On a terminal a bar redraws in place as tqdm usually does. When stderr is not a terminal (a log
file, a pipe, a CI job) a bar prints one whole line at most every :data:`LOG_INTERVAL_S`
seconds instead of a flood of carriage-return redraws. Library modules call it with their own
``progress`` switch; commands turn it off with ``--no-progress``.
"""

from __future__ import annotations

import sys

#: Seconds between the lines a bar prints when stderr is not a terminal.
LOG_INTERVAL_S = 5.0
#: Seconds between redraws on a terminal (tqdm's own default).
TERMINAL_INTERVAL_S = 0.1


def bar_options(enabled: bool = True, stream=None) -> dict:
    """``tqdm`` keyword arguments for a bar that is shown when ``enabled``, on ``stream`` (default stderr).

    Use as ``tqdm(total=n, desc="...", **bar_options(progress))``.
    """
    stream = sys.stderr if stream is None else stream
    if not enabled:
        return {"disable": True, "file": stream}
    if is_terminal(stream):
        return {"disable": False, "file": stream, "mininterval": TERMINAL_INTERVAL_S}
    return {"disable": False, "file": LineWriter(stream), "mininterval": LOG_INTERVAL_S, "ascii": True}


def is_terminal(stream) -> bool:
    """Whether ``stream`` is an open terminal."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


class LineWriter:
    """A file for tqdm that turns each in-place redraw into one whole line (for logs and pipes).

    tqdm writes ``"\\r" + status + padding`` per redraw and blank redraws to clear; here each
    non-blank status becomes a line of its own, and a status equal to the last one is not repeated.
    """

    def __init__(self, stream):
        self.stream = stream
        self._last = None

    def write(self, text: str) -> int:
        segments = [s.strip() for s in str(text).replace("\n", "\r").split("\r")]
        line = next((s for s in reversed(segments) if s), "")
        if line and line != self._last:
            self.stream.write(line + "\n")
            self._last = line
        return len(text)

    def flush(self) -> None:
        flush = getattr(self.stream, "flush", None)
        if flush is not None:
            flush()
