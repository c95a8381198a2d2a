"""An advisory lock per build folder, held for the whole run.

``BuildLock(folder)`` takes an exclusive ``flock`` on ``folder/.lock`` without waiting and writes
its pid into it. A second run into the same folder is refused at once, naming the folder and the
holder's pid. The kernel drops the lock when its process dies, however it dies, so a lock file
left by a killed run is simply taken over, with a notice naming the dead pid. The file is never
deleted (deleting it would let two runs lock two different files); releasing empties it.
"""

from __future__ import annotations

import errno
import os
import sys
from pathlib import Path

from gtrefine.errors import BuildError, UserError
from gtrefine.io.safe import open_no_follow

LOCK_NAME = ".lock"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class BuildLock:
    """Context manager: the exclusive lock of one build folder (``BuildError`` if another run holds
    it)."""

    def __init__(self, folder: str | os.PathLike, error: type[UserError] = BuildError):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.error = error
        self.fd: int | None = None

    def acquire(self) -> None:
        import fcntl

        try:  # never through a link at .lock: a link there would have its target truncated
            fd = open_no_follow(self.path, os.O_RDWR | os.O_CREAT, 0o644, self.error)
        except OSError as err:
            raise self.error(
                f"{self.folder}: cannot write in the output folder ({err.strerror}); "
                "choose a writable --out"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise self.error(
                    f"{self.folder}: another build is running into this folder (pid "
                    f"{holder or 'unknown'}, "
                    f"lock {self.path}); wait for it to finish, or build into another --out or "
                    "--name"
                ) from None
            raise
        previous = os.pread(fd, 64, 0).decode(errors="replace").strip()
        if previous.isdigit() and int(previous) != os.getpid():
            state = "no longer running" if not _pid_alive(int(previous)) else "not holding it"
            print(
                f"notice: {self.path}: taking over the lock of pid {previous} ({state}); "
                "its unfinished frames are resumed",
                file=sys.stderr,
            )
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        os.fsync(fd)
        self.fd = fd

    def release(self) -> None:
        if self.fd is None:
            return
        import fcntl

        try:
            os.ftruncate(self.fd, 0)
        finally:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None

    def __enter__(self) -> "BuildLock":
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
