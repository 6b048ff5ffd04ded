"""The lock of an output folder: an exclusive, non-blocking ``fcntl.flock`` on
``DIR/.jaxrace.lock`` held while a run writes there. It dies with its process, so a killed
run never blocks the next one; the lock file names the holder (pid, kind, start time).
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from pathlib import Path

from jaxrace.outputs_files import LOCK_FILE, OutputError, _now


class _Lock:
    """Exclusive, non-blocking flock on ``DIR/.jaxrace.lock`` (removed again on release)."""

    def __init__(self, folder: Path, kind: str):
        self.path = folder / LOCK_FILE
        self.fd: int | None = None
        for _ in range(20):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                raise OutputError(f"{folder}: output folder is not writable ({exc.strerror or exc})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                holder = _read_lock_info(fd)
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise OutputError(f"another jaxrace run ({holder}) is writing to {folder}; "
                                      "wait for it or choose another output folder") from None
                raise OutputError(f"{folder}: cannot lock the output folder ({exc.strerror or exc})") from None
            # the file may have been removed by the previous holder between open and flock:
            # only a lock on the inode that is still at self.path counts
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self.fd = fd
                info = f"pid {os.getpid()}, kind {kind}, started {_now()}\n".encode()
                os.ftruncate(fd, 0)
                os.pwrite(fd, info, 0)
                return
            os.close(fd)
        raise OutputError(f"{folder}: cannot lock the output folder (lock file keeps changing)")

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            self.path.unlink()  # while still holding it: nobody can lock the old inode after this
        with contextlib.suppress(OSError):
            fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None


def _read_lock_info(fd: int) -> str:
    try:
        text = os.pread(fd, 200, 0).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return text or "pid unknown"


def lock_holder(path: str | os.PathLike) -> str | None:
    """Who holds the lock of output folder ``path`` ("pid N, kind K, started T"), None if nobody."""
    lock = Path(path) / LOCK_FILE
    try:
        fd = os.open(lock, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return _read_lock_info(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
