"""What every command line of the project shares: bad input is refused in one line, and a run
told to stop (Ctrl-C, SIGTERM) ends as it would after Ctrl-C."""
from __future__ import annotations

import argparse
import signal
import threading
from contextlib import contextmanager
from typing import Iterator


class Parser(argparse.ArgumentParser):
    """argparse's parser, whose errors (an unknown option, a missing or malformed value) are one
    line on stderr, naming the problem and where to read more, with exit status 2: the usage
    block argparse prints first buries the line that matters."""

    def error(self, message: str) -> None:
        self.exit(2, f"{self.prog}: error: {message} (see: {self.prog} --help)\n")


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, as Ctrl-C raises KeyboardInterrupt."""


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises `Terminated`: the block's own clean-up runs (worker
    processes stopped, records whole), where the default would end the process at once and
    leave its workers and their queues behind. Outside the main thread, nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise Terminated()
    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
