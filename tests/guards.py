"""Test helpers that turn a hang into a failure."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator


@contextlib.contextmanager
def deadline(seconds: int) -> Iterator[None]:
    """Fail with AssertionError if the block runs longer than `seconds` (SIGALRM).

    Not a timing test: the bound is far above the normal run time; it only
    keeps a hanging call (an infinite solver loop) from stalling the suite.
    """
    def fail(signum, frame):
        raise AssertionError(f"still running after {seconds} s: hangs")

    previous = signal.signal(signal.SIGALRM, fail)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
