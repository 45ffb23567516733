"""Turn the errors a user can fix into one clear sentence instead of a traceback."""

from __future__ import annotations

import sys
from contextlib import contextmanager


class UsageError(ValueError):
    """A bad command line; the message says what is valid."""


def user_errors() -> tuple[type[BaseException], ...]:
    from vdgns.data.dataset import DataError
    from vdgns.data.schema import SchemaError
    from vdgns.tracking import TrackingError

    return (DataError, SchemaError, TrackingError, UsageError)


@contextmanager
def friendly():
    """Print ``error: <message>`` and exit with status 2 for a user error."""
    try:
        yield
    except user_errors() as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


def run_main(main, *args) -> int:
    """``main(*args)`` of an entry point with user errors as one line on stderr, exit status 2."""
    with friendly():
        main(*args)
    return 0
