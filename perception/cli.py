"""What the perception command lines share."""
from __future__ import annotations

import argparse

import torch


def apply_threads(parser: argparse.ArgumentParser, threads: int | None) -> None:
    """Sets torch's CPU threads from --threads (None leaves torch's default); a count below 1 is
    a usage error (exit 2)."""
    if threads is None:
        return
    if threads < 1:
        parser.error("--threads must be >= 1")
    torch.set_num_threads(threads)
