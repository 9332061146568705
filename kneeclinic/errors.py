"""One way to tell a user what a plugin's exception was and where it was raised."""

from __future__ import annotations

import traceback


def describe_exception(exc: BaseException) -> str:
    """``Type: message at file:line`` (the innermost frame), for load errors and safety events."""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" at {frames[-1].filename}:{frames[-1].lineno}" if frames else ""
    return f"{type(exc).__name__}: {exc}{where}"
