"""One BLAS thread for small products (imports nothing of koopreach).

OpenBLAS's threads cost more than they save on the fits' small Gram and
Cholesky products, and erratically so: a (2646 × 242) syrk took 6–13 ms on
one thread and 9–92 ms on two inside a fit of the quarter car (2-core
machine).  Large products (the 16-state chain's (11 628 × 1904) Gram: 1.2 s
on one thread, 0.73 s on two) keep the threads.  A whole fit runs on one
thread, and its large products get the caller's threads back: after a
threaded call OpenBLAS's workers spin on the other core (on this machine's
two hyperthreads of one core they slowed the quarter car's fit from 0.099
to 0.124 s, and doubled its CPU time).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from contextvars import ContextVar
from functools import cache

from threadpoolctl import ThreadpoolController

__all__ = ["SMALL_WORK", "blas_threads_for", "one_blas_thread"]

#: Multiply-adds below which a BLAS call runs on one thread.
SMALL_WORK = 1e9


@cache
def _controller() -> ThreadpoolController:
    # Created on first use, after numpy's and scipy's BLAS are loaded.
    return ThreadpoolController()


#: BLAS threads of the caller of the outermost `one_blas_thread` block (None outside).
_CALLER_THREADS: ContextVar[int | None] = ContextVar("koopreach_blas_threads", default=None)
#: True where BLAS already runs on one thread by a `one_blas_thread` block.
_ONE_THREAD: ContextVar[bool] = ContextVar("koopreach_one_blas_thread", default=False)


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block on one BLAS thread (its products are all small).

    The queries' products are (N, n) by (n, n): the threads only spin,
    doubling the CPU time for the same wall time.  A `blas_threads_for`
    block inside it with large work gets the caller's threads back.  Directly
    inside another such block it costs nothing (the limit is already set),
    so per-call helpers (`Polynomial`) can use it.
    """
    if _ONE_THREAD.get():
        yield
        return
    controller = _controller()
    caller = _CALLER_THREADS.get()
    if caller is None:
        caller = max((lib.num_threads
                      for lib in controller.select(user_api="blas").lib_controllers), default=1)
    tokens = _CALLER_THREADS.set(caller), _ONE_THREAD.set(True)
    try:
        with controller.limit(limits=1, user_api="blas"):
            yield
    finally:
        _ONE_THREAD.reset(tokens[1])
        _CALLER_THREADS.reset(tokens[0])


@contextmanager
def blas_threads_for(work: float) -> Iterator[None]:
    """Run the block on one BLAS thread when it does fewer than `SMALL_WORK` multiply-adds.

    Larger work runs on the caller's threads: those of the code around the
    outermost `one_blas_thread` block it is in, if any.

    Parameters
    ----------
    work : float
        Multiply-adds of the BLAS calls in the block (e.g. ``N·M²`` for a
        Gram matrix of an (N, M) table).
    """
    caller = _CALLER_THREADS.get()
    if work < SMALL_WORK:
        context = one_blas_thread()
    elif caller is None:
        context = nullcontext()
    else:
        context = _restored(caller)
    with context:
        yield


@contextmanager
def _restored(caller: int) -> Iterator[None]:
    """The caller's `caller` BLAS threads back, inside a `one_blas_thread` block."""
    token = _ONE_THREAD.set(False)
    try:
        with _controller().limit(limits=caller, user_api="blas"):
            yield
    finally:
        _ONE_THREAD.reset(token)
