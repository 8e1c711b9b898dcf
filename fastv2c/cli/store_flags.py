"""``--no-verify``, the flag of every command that reads a store's arrays at its start (train, evaluate, localize).

By default such a command first compares the arrays it reads with the checksums in the store's
manifest (:meth:`fastv2c.store.FrameStore.open` with ``verify=True``), so a damaged store, or
one whose subject and gesture arrays were swapped, is refused before any work rather than trained on.
"""

from __future__ import annotations

import argparse
import contextlib

#: What verifying costs (docs/benchmarks.md, "Store verification"): SHA-256 at about 1.1 GB/s on one core,
#: 0.23-0.34 s measured on a 7,650-frame synthetic store (275 MB), so about 2.5 s for the 76K-frame one.
VERIFY_COST = "SHA-256 of the arrays read: about 2.5 s for a 76K-frame store (2.7 GB) once it is in the page cache"


def add_no_verify_flag(parser: argparse.ArgumentParser) -> None:
    """Add ``--no-verify`` (``args.no_verify``) to ``parser``."""
    parser.add_argument("--no-verify", action="store_true", dest="no_verify",
                        help="skip checking the store's arrays against the checksums in its manifest before "
                             f"starting ({VERIFY_COST}); a store without checksums needs it")


def unverifiable_hint(exc: Exception) -> str:
    """The message of a :class:`~fastv2c.store.StoreUnverifiable` with the flag that gets past it."""
    return f"{exc}; or pass --no-verify to use it unchecked"


@contextlib.contextmanager
def with_unverifiable_hint():
    """Re-raise a :class:`~fastv2c.store.StoreUnverifiable` with :func:`unverifiable_hint`'s message."""
    from fastv2c.store import StoreUnverifiable
    from fastv2c.errors import hints_of, with_hints
    try:
        yield
    except StoreUnverifiable as exc:
        raise with_hints(StoreUnverifiable(unverifiable_hint(exc)), *hints_of(exc)) from None
