"""One BLAS thread for small products (imports nothing of koopreach).

OpenBLAS's threads cost more than they save on the fits' small Gram and
Cholesky products, and erratically so: a (2646 × 242) syrk took 6–13 ms on
one thread and 9–92 ms on two inside a fit of the quarter car (2-core
machine).  Large products (the 16-state chain's (11 628 × 1904) Gram: 1.2 s
on one thread, 0.73 s on two) keep the threads.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from functools import cache

from threadpoolctl import ThreadpoolController

__all__ = ["SMALL_WORK", "blas_threads_for", "one_blas_thread"]

#: Multiply-adds below which a BLAS call runs on one thread.
SMALL_WORK = 1e9


@cache
def _controller() -> ThreadpoolController:
    # Created on first use, after numpy's and scipy's BLAS are loaded.
    return ThreadpoolController()


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block on one BLAS thread (its products are all small).

    The queries' products are (N, n) by (n, n): the threads only spin,
    doubling the CPU time for the same wall time.
    """
    with _controller().limit(limits=1, user_api="blas"):
        yield


@contextmanager
def blas_threads_for(work: float) -> Iterator[None]:
    """Run the block on one BLAS thread when it does fewer than `SMALL_WORK` multiply-adds.

    Parameters
    ----------
    work : float
        Multiply-adds of the BLAS calls in the block (e.g. ``N·M²`` for a
        Gram matrix of an (N, M) table).
    """
    with one_blas_thread() if work < SMALL_WORK else nullcontext():
        yield
