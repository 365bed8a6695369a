"""What the ``dempc`` commands share: the one-line failure with its exit code, and stdout
kept for a command's own output while native libraries write."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from typing import NoReturn

import typer


def fail(message: str, code: int) -> NoReturn:
    """``dempc: message`` on stderr and exit ``code`` (2 bad input, 1 a failed solve or run)."""
    typer.echo(f"dempc: {message}", err=True)
    raise typer.Exit(code)


@contextlib.contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """Native libraries (IPOPT, BLAS error handlers) write to file descriptor 1; keep stdout
    for the command's own output (the --json object) by pointing fd 1 at stderr meanwhile."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
