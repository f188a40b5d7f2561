"""Files written whole or not at all: the datasets, checkpoints, predictions, trial records and
reports all go through here, so that an interrupted run never leaves half a file behind.

A file is written under a temporary name in its own folder (so the final rename is atomic) and
renamed over the target only once complete. The temporary name is unique, so two processes
writing one file at once (two generators growing one dataset) never take each other's file.
"""
from __future__ import annotations

import os
import tempfile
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
