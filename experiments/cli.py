"""What every entry point shares: input errors end the run with a message, not a traceback."""

from __future__ import annotations

import json
import sys
from typing import Callable

from jaxpose.errors import JaxposeInputError


def run_and_report(job: Callable[[], dict]) -> int:
    """Run ``job``; print its summary as the last stdout line (JSON) and return 0, or print
    the input error on stderr and return 2."""
    try:
        summary = job()
    except JaxposeInputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0
