"""The one error style of the command-line tools (`python -m mapping_jax.maps`, `experiments.*`).

An ordinary mistake (a missing file, a bad value) prints a single line
`error: <what is wrong>` to stderr and exits with status 2, like argparse's
own usage errors; no traceback. Warnings (e.g. a damaged checkpoint skipped)
print as one `warning: <what>` line.
"""

from __future__ import annotations

import sys
import warnings
from typing import NoReturn


def exit_with_error(message: object) -> NoReturn:
    """Print `error: message` to stderr and exit with status 2."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(2)


def plain_warnings() -> None:
    """Show Python warnings as `warning: message` lines on stderr (no file and line of the source)."""
    warnings.showwarning = lambda message, *_args, **_kwargs: print(f"warning: {message}", file=sys.stderr, flush=True)
