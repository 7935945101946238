"""What every entry point shares: the compilation cache flags, and input errors that end the
run with a message, not a traceback."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Callable

from jaxpose import compilation
from jaxpose.errors import JaxposeInputError


def parse_args(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> argparse.Namespace:
    """``parser``'s arguments plus ``--compile-cache`` / ``--no-compile-cache``, parsed and the
    cache set up (logged on stderr)."""
    compilation.add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    # Importing orbax already gave the root logger a WARNING-level handler (absl): let the
    # package's own INFO records (cache, compile counts, first step) through it.
    logging.getLogger("jaxpose").setLevel(logging.INFO)
    # Orbax reports every checkpoint save at INFO through absl: ~800 lines in one cv_fold run,
    # between the progress bars. Its warnings and errors still show.
    logging.getLogger("absl").setLevel(logging.WARNING)
    compilation.configure(args)
    return args


def exit_status(command: Callable[[], object]) -> int:
    """Run ``command`` (which prints its own output): 0, or its input error on stderr and 2."""
    try:
        command()
    except JaxposeInputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def run_and_report(job: Callable[[], dict]) -> int:
    """Run ``job``; print its summary as the last stdout line (JSON) and return 0, or print
    the input error on stderr and return 2."""
    return exit_status(lambda: print(json.dumps(job())))
