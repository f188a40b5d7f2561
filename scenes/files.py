"""Files written whole or not at all: the datasets, checkpoints, predictions, trial records and
reports all go through here, so that an interrupted run never leaves half a file behind; and
folders written by one run at a time (`folder_lock`).

A file is written under a temporary name in its own folder (so the final rename is atomic) and
renamed over the target only once complete. The temporary name is unique, so two processes
writing one file at once (two generators growing one dataset) never take each other's file.
"""
from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

FILE_MODE = 0o644  # mkstemp makes files private; what we write is for everyone to read


@contextmanager
def replaced_atomically(path: Path | str) -> Iterator[Path]:
    """Yields a fresh temporary path beside `path`, with the same suffix (writers such as
    numpy's savez and OpenCV's imwrite go by it). On leaving the block without an error the
    temporary file replaces `path`; on an error it is removed and `path` is left as it was."""
    path = Path(path)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.",
                                suffix=f".tmp{path.suffix}")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: Path | str, data: bytes) -> None:
    """`data` as the whole of `path`, flushed to disk before the rename."""
    with replaced_atomically(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def write_text_atomic(path: Path | str, text: str) -> None:
    """`text` (UTF-8) as the whole of `path`."""
    write_bytes_atomic(path, text.encode("utf-8"))


LOCK_FILE = ".lock"


class FolderLocked(RuntimeError):
    """Another process holds the folder's lock."""


@contextmanager
def folder_lock(folder: Path | str) -> Iterator[None]:
    """Holds the lock of an existing `folder` for the block, or raises FolderLocked, in one line
    naming the holder, when another process holds it. The lock is the operating system's
    (flock on folder/.lock): it goes with its holder however that ends, so a killed run's lock
    is simply taken over; the file only tells the next comer who holds it."""
    folder = Path(folder)
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, FILE_MODE)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise FolderLocked(f"{folder} is in use by {holder}: wait for it to end, or stop it, "
                           "or choose another folder") from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                  "since": time.strftime("%Y-%m-%d %H:%M:%S"),
                                  "command": " ".join(sys.argv)}).encode(), 0)
        yield
    finally:
        os.ftruncate(fd, 0)
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _holder(fd: int) -> str:
    """Who holds a lock, from its file (written just after the lock was taken: may be empty)."""
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        return (f"process {info['pid']} on {info['host']} since {info['since']} "
                f"({info['command']})")
    except (ValueError, KeyError, TypeError, OSError):
        return "another process"
