"""Shared fixtures."""

from __future__ import annotations

import pytest

import koopreach as kr


@pytest.fixture
def fit_counter(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Record the sign of every eigenfunction fit (`KoopmanReach._fit_tube` call)."""
    calls: list[int] = []
    original = kr.KoopmanReach._fit_tube

    def counting(self, model, S, sign, horizon):
        calls.append(sign)
        return original(self, model, S, sign, horizon)

    monkeypatch.setattr(kr.KoopmanReach, "_fit_tube", counting)
    return calls
