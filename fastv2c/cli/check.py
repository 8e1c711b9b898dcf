"""``fastv2c check STORE``: verify a store's array files against the checksums in its manifest.

Prints one line per array file (``OK``, ``MISMATCH``, ``MISSING`` or ``UNRECORDED``), then whether
the arrays' shapes and dtypes match the manifest. Exit status 0 only when every file matches its
checksum; 1 when a file differs or is missing (DAMAGED), or when the manifest records no checksum
for a file (UNVERIFIABLE: a store written before checksums were recorded, or whose checksums were
removed, is not known to be good).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fastv2c.cli import command_options
from fastv2c.cli.flag_hints import in_flags


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("store", metavar="STORE", help="store made by `fastv2c preprocess`")


def run(args) -> int:
    from fastv2c.store import (
        MISMATCH,
        MISSING,
        UNRECORDED,
        read_manifest,
        verify_checksums,
    )
    from fastv2c.files import folder_lock

    manifest = read_manifest(args.store)  # FileNotFoundError/ValueError: one line from the CLI
    with folder_lock(args.store, shared=True, what="check the store"):
        manifest = read_manifest(args.store)  # again under the lock: a writer may have just replaced it
        results = verify_checksums(args.store, manifest)
        structure = _structure_problem(args.store, manifest)
    width = max(len(name) for name, _, _ in results)
    for name, status, detail in results:
        print(f"{name:<{width}}  {status}" + ("" if status == "OK" else f"  ({detail})"))
    bad = [name for name, status, _ in results if status in (MISMATCH, MISSING)]
    unrecorded = [name for name, status, _ in results if status == UNRECORDED]
    print(f"shapes and dtypes: {structure or 'OK'}")
    if bad or structure:
        print(f"{args.store}: DAMAGED ({', '.join(bad) or 'array shapes'}); rebuild it with "
              "`fastv2c preprocess --overwrite`")
        return 1
    if unrecorded:
        what = "no checksums" if len(unrecorded) == len(results) else f"no checksum for {', '.join(unrecorded)}"
        print(f"{args.store}: UNVERIFIABLE: the manifest records {what} (a store written before fastv2c recorded "
              "them, or its checksums removed), so it is not known to be good; rebuild it with "
              "`fastv2c preprocess --overwrite`")
        return 1
    return 0


def _structure_problem(path, manifest: dict) -> str | None:
    """What is wrong with the arrays' shapes or dtypes (every reference source tried), or ``None``."""
    from fastv2c.store import FrameStore

    try:
        for source in sorted(manifest["ref_sources"]):
            FrameStore(Path(path), manifest, source).close()  # the caller holds the lock
    except (FileNotFoundError, ValueError, KeyError, TypeError) as exc:
        return in_flags(exc, "check", command_options)  # its hints (preprocess(..., overwrite=True)) as flags
    return None
