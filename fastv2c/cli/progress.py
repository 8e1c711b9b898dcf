"""The one progress flag every command takes: ``--no-progress`` (``--quiet``, its old name, still works).

How the bars draw (in place on a terminal, a line every few seconds in a log) is
:mod:`fastv2c.progress`'s business; commands only pass ``progress=not args.no_progress`` on.
"""

from __future__ import annotations

import argparse


def add_progress_flag(parser: argparse.ArgumentParser) -> None:
    """Add ``--no-progress`` to ``parser`` (``args.no_progress``) and the hidden alias ``--quiet``."""
    parser.add_argument("--no-progress", action="store_true", dest="no_progress", help="no progress bars")
    # scripts written for preprocess/voxelize before the flag was unified keep working
    parser.add_argument("--quiet", action="store_true", dest="no_progress", help=argparse.SUPPRESS)
