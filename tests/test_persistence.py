"""Issue 9.14: sets saved without pickle answer identically in a fresh process."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import koopreach as kr

PAPER_BALL = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)

FRESH = """
import sys, numpy as np, koopreach as kr
R = kr.load(sys.argv[1])
X = np.load(sys.argv[2])
np.save(sys.argv[3], R.level(X))
np.save(sys.argv[4], R.contains(X))
"""


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_saved_set_answers_bitwise_identically_in_a_fresh_process(tmp_path, direction):
    R = getattr(kr.KoopmanReach(kr.quarter_car()), direction)(PAPER_BALL, 0.3,
                                                              params={"Ks1": 6000.0})
    lo, hi = R.bounds()
    X = lo + np.random.default_rng(2).random((3000, 4)) * (hi - lo)
    path = tmp_path / "set.npz"
    R.save(path)
    np.save(tmp_path / "X.npy", X)
    # Readable as plain arrays plus JSON, with no pickle.
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
    assert meta["set"]["kind"] == "ReachableSet" and meta["set"]["params"] == {"Ks1": 6000.0}
    subprocess.run([sys.executable, "-c", FRESH, str(path), str(tmp_path / "X.npy"),
                    str(tmp_path / "level.npy"), str(tmp_path / "inside.npy")], check=True)
    np.testing.assert_array_equal(np.load(tmp_path / "level.npy"), R.level(X))
    np.testing.assert_array_equal(np.load(tmp_path / "inside.npy"), R.contains(X))
    loaded = kr.load(path)
    assert loaded.diagnostics.to_dict() == R.diagnostics.to_dict()
    # contains decides most states from the inverse guess: its error bound is kept.
    errors = [seg.guess_error for seg in R.fit.conjugacy.segments]
    assert None not in errors
    assert [seg.guess_error for seg in loaded.fit.conjugacy.segments] == errors
    assert ([seg.chord_errors for seg in loaded.fit.conjugacy.segments]
            == [seg.chord_errors for seg in R.fit.conjugacy.segments])
    residuals = [seg.guess_residuals for seg in R.fit.conjugacy.segments]
    assert all(len(r) == 3 for r in residuals)  # without them no row is settled inside
    assert [seg.guess_residuals for seg in loaded.fit.conjugacy.segments] == residuals
    assert loaded.state_labels == R.state_labels and loaded.base_set == PAPER_BALL


def test_nested_and_plain_sets_round_trip(tmp_path):
    reach = kr.KoopmanReach(kr.quarter_car())
    R = reach.forward(kr.Box([0.4, 0.4, -0.1, -0.1], [0.6, 0.6, 0.1, 0.1]), 0.1)
    for S in (kr.Ellipsoid([0.0, 1.0], [[2.0, 0.3], [0.3, 1.0]]), kr.Ball([1.0], 2.0), R):
        S.save(tmp_path / "s.npz")
        X = np.random.default_rng(0).normal(size=(500, S.ndim)) * 0.3 + S.bounds()[0]
        np.testing.assert_array_equal(kr.load(tmp_path / "s.npz").level(X), S.level(X))


def test_sets_defined_by_code_refuse_to_save(tmp_path):
    S = kr.LevelSet(lambda X: np.sum(X**2, axis=1) - 1.0, 2, ([-1, -1], [1, 1]))
    with pytest.raises(TypeError, match="cannot save a set of type LevelSet"):
        S.save(tmp_path / "s.npz")
    np.savez(tmp_path / "plain.npz", a=np.zeros(2))
    with pytest.raises(ValueError, match="not a koopreach set file"):
        kr.load(tmp_path / "plain.npz")
    # Before: numpy's messages about pickled data or .npy files.
    (tmp_path / "text.npz").write_text("not an archive")
    np.save(tmp_path / "array.npy", np.zeros(3))
    for path in (tmp_path / "text.npz", tmp_path / "array.npy"):
        with pytest.raises(ValueError, match="is not a koopreach set file"):
            kr.load(path)


def test_another_basis_family_round_trips(tmp_path):
    from koopreach.koopman.basis import MonomialBasis

    reach = kr.KoopmanReach(kr.quarter_car(), basis=MonomialBasis)
    R = reach.forward(PAPER_BALL, 0.1)
    assert all(type(s.ef.basis) is MonomialBasis for s in R.fit.conjugacy.segments)
    R.save(tmp_path / "m.npz")
    X = PAPER_BALL.sample(300, seed=5) * [1.0, 2.0, 1.0, 5.0]
    np.testing.assert_array_equal(kr.load(tmp_path / "m.npz").level(X), R.level(X))
    with pytest.raises(TypeError, match="basis must be"):
        kr.KoopmanReach(kr.quarter_car(), basis="legendre")


def test_a_segment_start_box_round_trips():
    """A segment's start box (cheap rejection) survives `fit_record` / `fit_from_record`."""
    import dataclasses

    from koopreach.estimator.records import fit_from_record, fit_record
    from koopreach.koopman.conjugacy import Conjugacy

    fit = kr.KoopmanReach(kr.quarter_car()).forward(PAPER_BALL, 0.1).fit
    first, *rest = fit.conjugacy.segments
    boxed = first.with_start_states(PAPER_BALL.sample(200, seed=1))
    fit = dataclasses.replace(fit, conjugacy=Conjugacy(fit.sign, (boxed, *rest)))
    arrays: dict = {}
    back = fit_from_record(json.loads(json.dumps(fit_record(fit, "f", arrays))), "f", arrays,
                           PAPER_BALL).conjugacy.segments[0]
    np.testing.assert_array_equal(back.start_box.lower, boxed.start_box.lower)
    np.testing.assert_array_equal(back.start_box.upper, boxed.start_box.upper)
    assert back.guess_error == boxed.guess_error


def test_a_record_without_guess_residuals_loads_and_answers_as_level():
    """Files written before `Segment.guess_residuals` load with none, and answer ``level <= 0``.

    (That a segment without them settles no row inside is
    tests/test_conjugacy.py's.)
    """
    from koopreach.estimator.reachable_set import ReachableSet
    from koopreach.estimator.records import fit_from_record, fit_record

    R = kr.KoopmanReach(kr.quarter_car()).forward(PAPER_BALL, 0.3)
    arrays: dict = {}
    meta = json.loads(json.dumps(fit_record(R.fit, "f", arrays)))
    for seg in meta["segments"]:
        del seg["guess_residuals"]
    fit = fit_from_record(meta, "f", arrays, PAPER_BALL)
    assert all(seg.guess_residuals == () for seg in fit.conjugacy.segments)
    old = ReachableSet(fit, R.t, R.method, R.params)
    X0 = PAPER_BALL.center + (PAPER_BALL.sample_boundary(4000, seed=2) - PAPER_BALL.center) \
        * np.random.default_rng(3).uniform(0.95, 1.05, (4000, 1))
    X = R.pushforward(X0)[0]
    np.testing.assert_array_equal(old.contains(X), R.level(X) <= 0)
