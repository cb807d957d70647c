"""Running work over many parameter values: serially or on an executor.

`run_tasks` is how every loop over parameter values in koopreach
(`koopreach.sensitivity`, `koopreach.reach_union`,
`koopreach.design_sweep`) runs: serially, or on any
`concurrent.futures.Executor` (a process pool, a Dask cluster's
``client.get_executor()``), with the same results in the same order either
way — the same up to floating-point rounding: a BLAS with another number of
threads, or data at other memory alignments, sums in another order (relative
differences of about 1e-9 were seen between a multithreaded parent and
single-threaded Dask workers).  Work crosses process boundaries by
pickling, so the systems and sets must pickle: `koopreach.quarter_car` and
the sets of `koopreach.sets` do; a `control.nlsys` pickles when its update
function is a module-level function, not a lambda or a closure.  Give each
worker process one BLAS thread (``OMP_NUM_THREADS=1`` in its environment,
as Dask does): several fits running at once with multithreaded BLAS
oversubscribe the cores and run several times slower.
"""

from __future__ import annotations

import concurrent.futures
import warnings
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from tqdm import tqdm  # tqdm.auto warns in notebooks without ipywidgets

__all__ = ["run_tasks"]

T = TypeVar("T")


def _recording(fn: Callable[..., T], args: tuple) -> tuple[T, list[tuple[type, str]]]:
    """Call ``fn(*args)``, recording its warnings as picklable (category, message) pairs."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fn(*args)
    return result, [(w.category, str(w.message)) for w in caught]


def run_tasks(fn: Callable[..., T], tasks: Sequence[tuple], executor: Any = None,
              progress: bool = True, desc: str | None = None) -> list[T]:
    """Compute ``[fn(*args) for args in tasks]``, serially or on an executor.

    The results come back in the order of `tasks` whatever the executor, and
    the warnings issued inside each call (e.g. `koopreach.AccuracyWarning`
    from a worker process) are re-issued here, in task order, so that
    warning filters (``pytest -W error``) behave as in a serial run.  Thread
    pools work but may attribute a warning to the wrong task, because the
    warning filters are process-global.

    Parameters
    ----------
    fn : callable
        A module-level function (it is pickled by reference for process
        pools and Dask).
    tasks : sequence of tuple
        Positional arguments of each call; they must pickle for process
        pools and Dask.
    executor : concurrent.futures.Executor, optional
        Where to run the calls, e.g. ``ProcessPoolExecutor(2)`` or
        ``distributed.Client(...).get_executor()``.  None (default): serially
        in this process.
    progress : bool
        Show a tqdm progress bar over the calls (default True).
    desc : str, optional
        Label of the progress bar.

    Returns
    -------
    list
        The results, one per task, in order.

    Raises
    ------
    TypeError
        If `executor` is neither None nor a `concurrent.futures.Executor`.
    """
    if executor is not None and not isinstance(executor, concurrent.futures.Executor):
        raise TypeError("executor must be a concurrent.futures.Executor or None, got "
                        f"{type(executor).__name__}")
    outcomes: list[tuple[T, list[tuple[type, str]]]] = []
    with tqdm(total=len(tasks), desc=desc, disable=not progress, leave=False) as bar:
        if executor is None:
            for args in tasks:
                outcomes.append(_recording(fn, args))
                bar.update()
        else:
            futures = [executor.submit(_recording, fn, args) for args in tasks]
            try:
                for future in concurrent.futures.as_completed(futures):
                    future.result()  # raise the first failure as soon as it happens
                    bar.update()
            except BaseException:
                for future in futures:
                    future.cancel()
                raise
            outcomes = [future.result() for future in futures]
    for _, caught in outcomes:
        for category, message in caught:
            warnings.warn(message, category, stacklevel=3)
    return [result for result, _ in outcomes]
