"""The one error style of the command-line tools (`python -m mapping_jax.maps`, `experiments.*`).

An ordinary mistake (a missing file, a bad value) prints a single line
`error: <what is wrong>` to stderr and exits with status 2, like argparse's
own usage errors; no traceback.
"""

from __future__ import annotations

import sys
from typing import NoReturn


def exit_with_error(message: object) -> NoReturn:
    """Print `error: message` to stderr and exit with status 2."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(2)
