"""BLAS threads: one for small products, the machine's default for large ones."""

from __future__ import annotations

from contextlib import nullcontext

import numpy as np
from threadpoolctl import threadpool_info

import koopreach as kr
import koopreach.estimator.reach as reach
import koopreach.koopman.conjugacy as conjugacy
from koopreach._blas import SMALL_WORK, blas_threads_for, one_blas_thread


def _threads() -> list[int]:
    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def test_small_work_runs_on_one_thread_and_large_work_keeps_the_default():
    default = _threads()
    assert default  # numpy's BLAS is seen
    with blas_threads_for(SMALL_WORK / 10):
        assert set(_threads()) == {1}
    with blas_threads_for(SMALL_WORK * 10):
        assert _threads() == default
    with one_blas_thread():
        assert set(_threads()) == {1}
    assert _threads() == default


def test_large_work_inside_one_thread_gets_the_callers_threads_back():
    default = _threads()
    with one_blas_thread():
        with blas_threads_for(SMALL_WORK * 10):
            assert _threads() == default
            with one_blas_thread():  # nested: still the outermost caller's count
                assert set(_threads()) == {1}
                with blas_threads_for(SMALL_WORK * 10):
                    assert _threads() == default
        assert set(_threads()) == {1}
        with blas_threads_for(SMALL_WORK / 10):
            assert set(_threads()) == {1}
    assert _threads() == default


def test_a_fit_runs_on_one_thread(monkeypatch):
    """Threads left spinning by one large call slowed a whole fit (0.099 -> 0.124 s)."""
    seen = []

    def fit_tube(*args, **kwargs):
        seen.append(set(_threads()))
        return fitted(*args, **kwargs)

    fitted = reach.fit_tube
    monkeypatch.setattr(reach, "fit_tube", fit_tube)
    kr.KoopmanReach(kr.quarter_car()).forward(kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), 0.1)
    assert seen == [{1}]


def test_queries_answer_the_same_on_one_thread(monkeypatch):
    """The queries run on one BLAS thread: the same answers as on the default threads."""
    R = kr.KoopmanReach(kr.quarter_car()).forward(kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), 0.5)
    X = R.anchor_points(500, seed=3)
    conj = R._fit.conjugacy
    inside, states = R.contains(X), conj.pullback(X, 0.5)[0]
    monkeypatch.setattr(conjugacy, "one_blas_thread", nullcontext)
    assert np.array_equal(R.contains(X), inside)
    np.testing.assert_allclose(conj.pullback(X, 0.5)[0], states, rtol=0, atol=1e-12)
