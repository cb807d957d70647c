"""Shared fixtures."""

from __future__ import annotations

import pytest

import koopreach.estimator.reach as reach_module


@pytest.fixture
def fit_counter(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Record the sign of every eigenfunction fit (calls of `fit_tube` by the estimator)."""
    calls: list[int] = []
    original = reach_module.fit_tube

    def counting(model, S, sign, horizon, options):
        calls.append(sign)
        return original(model, S, sign, horizon, options)

    monkeypatch.setattr(reach_module, "fit_tube", counting)
    return calls
