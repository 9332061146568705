"""fsync a session file on its own thread, so the control loop never waits on the disk.

An HDF5 flush (which the writer does on the loop's thread) already makes the data
survive a killed process; the fsync that makes it survive a power cut can take
milliseconds, or much longer on a slow disk, and must not stall a 20 ms tick. The
writer asks for one at most once a second; this thread performs it.
"""

from __future__ import annotations

import os
import threading


class BackgroundFsync:
    """A daemon thread that fsyncs ``fd`` whenever asked; :meth:`stop` before the fd is closed."""

    def __init__(self, fd: int, *, name: str = "kneeclinic-fsync") -> None:
        self._fd = fd
        self._wanted = threading.Event()
        self._stopping = False
        self.error: OSError | None = None
        """The last fsync failure, for the writer to report on its next flush."""
        self.completed = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def request(self) -> None:
        self._wanted.set()

    def _run(self) -> None:
        while True:
            self._wanted.wait()
            self._wanted.clear()
            if self._stopping:
                return
            try:
                os.fsync(self._fd)
                self.completed += 1
            except OSError as exc:
                self.error = exc

    def stop(self) -> None:
        """Finish any fsync in progress and end the thread (the caller then syncs once more itself)."""
        self._stopping = True
        self._wanted.set()
        self._thread.join()
