"""Keep what solver libraries print off the user's stdout, thread by thread.

OSQP prints "Polishing not needed ..." through Python's ``sys.stdout`` on solves
even with ``verbose=False`` (osqp issue 785). Under ``run --json`` that corrupts the
JSON; on a terminal it garbles the screen. :func:`silenced_stdout` drops whatever the
*calling thread* writes to ``sys.stdout`` while it is active, and nothing that other
threads write: it swaps in a filtering stream once, then only flips a thread-local
flag per solve (no per-tick redirection of the process's stdout).
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO

_local = threading.local()


def _silenced() -> bool:
    return getattr(_local, "depth", 0) > 0


class _ThreadSilencingStream:
    """Wraps a text stream; writes from a thread inside :func:`silenced_stdout` are dropped."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        if _silenced():
            return len(text)
        return self._stream.write(text)

    def flush(self) -> None:
        if not _silenced():
            self._stream.flush()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


@contextmanager
def silenced_stdout() -> Iterator[None]:
    """Drop this thread's writes to ``sys.stdout`` inside the block."""
    if not isinstance(sys.stdout, _ThreadSilencingStream):
        sys.stdout = _ThreadSilencingStream(sys.stdout)  # type: ignore[assignment]
    _local.depth = getattr(_local, "depth", 0) + 1
    try:
        yield
    finally:
        _local.depth -= 1
