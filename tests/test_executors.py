"""Loops over parameter values on executors: same results, same order, warnings and progress.

"Same" is up to floating-point rounding: a BLAS with another number of threads
(or other memory alignment) sums in another order, which changes the last bits
of the fits; relative differences stay below 1e-7.
"""

from __future__ import annotations

import multiprocessing
import pickle
import warnings
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

import control as ct
import numpy as np
import pytest

import koopreach as kr
from koopreach.executors import run_tasks

S0 = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
TRAVEL = (1.0, 0.0, -1.0, 0.0)
RANGES = {"Ks1": (4000, 7000), "Kt": (70000, 200000)}
INTERVAL = {"Ks1": kr.Interval(5400, 6000)}
DESIGNS = {"Ks1": [5000.0, 6000.0]}


def _decay(t, x, u, params):
    return -params["a"] * x


@pytest.fixture(scope="module")
def car():
    return kr.quarter_car()


@pytest.fixture(scope="module")
def pool():
    """Two spawned workers with one BLAS thread each (as Dask's workers have): forked
    workers would inherit this process's multithreaded BLAS and oversubscribe the cores."""
    with pytest.MonkeyPatch.context() as patch:
        for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            patch.setenv(name, "1")
        with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
            pool.submit(abs, 0).result()  # start the workers while the variables are set
            yield pool


def test_work_units_pickle(car):
    for obj in (car, S0, kr.Box([0, 0], [1, 1]), kr.Ellipsoid([0, 0], np.eye(2)),
                kr.Interval(1, 2), kr.Bound(TRAVEL, 0.1, "travel")):
        assert pickle.loads(pickle.dumps(obj)) == obj or isinstance(obj, ct.NonlinearIOSystem)
    copy = pickle.loads(pickle.dumps(car))
    x = np.array([0.1, 0.2, -0.1, 0.3])
    np.testing.assert_array_equal(copy._rhs(0.0, x, [0.0]), car._rhs(0.0, x, [0.0]))
    # A module-level update function pickles (by reference); a lambda does not.
    pickle.dumps(ct.nlsys(_decay, None, states=1, inputs=0, outputs=1, params={"a": 1.0}))
    with pytest.raises((pickle.PicklingError, AttributeError)):
        pickle.dumps(ct.nlsys(lambda t, x, u, p: -x, None, states=1, inputs=0, outputs=1))
    # Reachable sets come back from workers.
    R = kr.KoopmanReach(car).forward(S0, 0.2)
    X = R.pushforward(S0.sample(100))[0]
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(R)).level(X), R.level(X))


def _same_rows(a, b):
    assert [r["parameter"] for r in a] == [r["parameter"] for r in b]
    for r, s in zip(a, b, strict=True):
        assert r.keys() == s.keys()
        for key, value in r.items():
            if isinstance(value, str):  # pytest >= 9.2 refuses approx on strings
                assert value == s[key], key
            else:
                assert value == pytest.approx(s[key], rel=1e-7, abs=1e-12), key


def _same_unions(a, b):
    assert a.values == b.values
    np.testing.assert_allclose(a.diagnostics["history"], b.diagnostics["history"], rtol=1e-6,
                               atol=1e-9)
    X = np.vstack([m.pushforward(S0.sample_boundary(100, seed=4))[0] for m in a.members])
    np.testing.assert_allclose(a.level(X), b.level(X), rtol=1e-9, atol=1e-9)


@pytest.fixture(scope="module")
def serial(car):
    """Serial reference results: a sensitivity table, a union, a design sweep."""
    return {
        "sensitivity": kr.sensitivity(car, S0, 0.2, RANGES, n_samples=1000, progress=False),
        "union": kr.reach_union(kr.KoopmanReach(car), S0, 0.2, INTERVAL, progress=False),
        "design": kr.design_sweep(car, S0, 0.2, [(TRAVEL, 0.5)], DESIGNS, progress=False),
    }


def _compare_all(car, serial, executor):
    _same_rows(kr.sensitivity(car, S0, 0.2, RANGES, n_samples=1000, executor=executor,
                              progress=False), serial["sensitivity"])
    _same_unions(kr.reach_union(kr.KoopmanReach(car), S0, 0.2, INTERVAL, executor=executor,
                                progress=False), serial["union"])
    design = kr.design_sweep(car, S0, 0.2, [(TRAVEL, 0.5)], DESIGNS, executor=executor,
                             progress=False)
    assert [p.params for p in design] == [p.params for p in serial["design"]]
    np.testing.assert_allclose([p.margins for p in design],
                               [p.margins for p in serial["design"]], rtol=1e-7, atol=1e-12)


def test_process_pool_gives_the_serial_results(car, serial, pool):
    _compare_all(car, serial, pool)


def test_dask_gives_the_serial_results(car, serial):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        _compare_all(car, serial, client.get_executor())


def test_worker_warnings_are_reissued(pool):
    tasks = [("fine", UserWarning), ("fit failed", kr.AccuracyWarning)]
    with pytest.warns(UserWarning) as record:
        results = run_tasks(warnings.warn, tasks, executor=pool, progress=False)
    assert results == [None, None]
    assert [(str(w.message), w.category) for w in record] == tasks


def test_worker_errors_propagate(pool):
    with pytest.raises(ValueError, match="could not convert"):
        run_tasks(float, [("1.5",), ("x",)], executor=pool, progress=False)


def test_order_is_kept_with_threads():
    with ThreadPoolExecutor(4) as executor:
        assert run_tasks(abs, [(-k,) for k in range(20)], executor=executor,
                         progress=False) == list(range(20))


def test_progress_bar(capsys):
    run_tasks(abs, [(-1,), (-2,)], progress=False)
    assert capsys.readouterr().err == ""
    run_tasks(abs, [(-1,), (-2,)], progress=True, desc="sweep")
    assert "sweep" in capsys.readouterr().err
