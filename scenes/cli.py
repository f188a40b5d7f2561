"""What every command line of the project shares: bad input is refused in one line."""
from __future__ import annotations

import argparse


class Parser(argparse.ArgumentParser):
    """argparse's parser, whose errors (an unknown option, a missing or malformed value) are one
    line on stderr, naming the problem and where to read more, with exit status 2: the usage
    block argparse prints first buries the line that matters."""

    def error(self, message: str) -> None:
        self.exit(2, f"{self.prog}: error: {message} (see: {self.prog} --help)\n")
