r"""`PullbackGuess`: a conjugacy's pull-back at one time, as one polynomial.

`Conjugacy.trace` decides most membership queries without Newton's method,
from the inverse guess ``x₀ ≈ inverse(E(−t) Φ(x))``: two polynomial
evaluations per state, Φ and the inverse guess, which are most of a large
query's cost.  At a fixed elapsed time t the pull-back ``x ↦ x₀`` is one
smooth map, and one polynomial approximates it about as well as that
composition does (the quarter car's forward set at 0.5 s: 9.7e-7 at the
conjugacy's degree 5, 1.2e-6 at degree 4, against 7.6e-7 for the inverse
guess), at half the cost per state or less.  A lower degree costs less per
state and leaves more states undecided, each of which then costs about
`FALLBACK_COST` evaluations: `PullbackGuess.cheapest` picks the degree of
least expected cost.

It is fitted on pairs ``(x, x₀)`` of states at t and their pre-images;
`koopreach.ReachableSet` makes them by pushing base-set states forward by
its conjugacy (`Conjugacy.pushforward`, whose Newton solves make x ↦ x₀
the very map a polished pull-back computes), drawn as the fit draws its
data: a shell around the base set's boundary, and its interior.  The
error is the largest distance on held-out pairs of the same distribution,
drawn over the image of the base set: an estimate (not a bound) of how far
a state of the reachable set has its guess from its pre-image.

That estimate holds near the pairs only.  A state away from them can have
a guess in the base set although its pre-image lies far outside (seen on a
forward set of a cubically damped oscillator at 10 s: 48 of 5000 states of
its bounds, decided inside from the guess while far outside).  So
the guess carries the pairs' forward map ``x₀ ↦ x`` too, fitted on the same
pairs over the base set's neighbourhood, where an "inside" guess lies: a
guess is `verified` where that map takes it back to its state as closely as
on the held-out pairs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .._blas import one_blas_thread
from .._rows import row_norm
from .basis import Basis, Polynomial

__all__ = ["FALLBACK_COST", "PullbackGuess"]

#: What a state the guess leaves undecided costs, in evaluations of a guess
#: of the conjugacy's degree: the conjugacy's route (Φ, the inverse guess
#: and Newton's steps; 41 on the quarter car's forward set at 0.5 s).
FALLBACK_COST = 40.0


@dataclass(frozen=True, eq=False)
class PullbackGuess:
    """``x₀ ≈ polynomial(x)``: pre-images at the base set's time of states at one time.

    Attributes
    ----------
    polynomial : Polynomial
        The guess, on the box of the fitted pairs' states (padded 5 %): it
        is used inside that box only.
    error : float
        Largest distance ``|polynomial(x) − x₀|`` (state units) on the
        held-out pairs inside the box.
    forward : Polynomial
        ``x ≈ forward(x₀)`` on the box of the pairs' pre-images (padded 5 %).
    round_trip : float
        Largest distance ``|forward(polynomial(x)) − x|`` (state units) on
        the held-out pairs inside both boxes.
    """

    polynomial: Polynomial
    error: float
    forward: Polynomial
    round_trip: float

    @classmethod
    def fit(cls, family: type[Basis], degree: int, pairs: tuple[np.ndarray, np.ndarray],
            held: tuple[np.ndarray, np.ndarray]) -> PullbackGuess | None:
        """Fit the guess on pairs of states and pre-images; measure it on held-out ones.

        Parameters
        ----------
        family : type of Basis
            The basis family (`LegendreBasis`, `MonomialBasis`), put on the
            box of the pairs' states (`Basis.on_data`).
        degree : int
            Its total degree.
        pairs : (X, X0), ndarrays (K, n)
            States at the set's time and their pre-images, fitted by least
            squares (`Basis.least_squares`).
        held : (X, X0), ndarrays (K', n)
            Held-out pairs of the same distribution, which measure `error`.

        Returns
        -------
        PullbackGuess or None
            None when no held-out pair lies in the boxes or an error is not
            finite.
        """
        # A few thousand pairs: a second BLAS thread would only spin.
        with np.errstate(all="ignore"), one_blas_thread():  # failures: a non-finite error
            candidate = _Candidate.fit(family, degree, pairs, held)
            return None if candidate is None else candidate.completed(pairs, held)

    @classmethod
    def cheapest(cls, family: type[Basis], degree: int, pairs: tuple[np.ndarray, np.ndarray],
                 held: tuple[np.ndarray, np.ndarray],
                 settles: Callable[[np.ndarray, float], np.ndarray]) -> PullbackGuess | None:
        """The guess of degree 1 … `degree` with the least expected cost per state.

        A guess of M_d terms that settles a fraction s_d of the held-out
        states costs about ``M_d + (1 − s_d) · FALLBACK_COST · M`` per state,
        M the terms at `degree` (an evaluation costs about k·M_d
        multiply-adds, and an undecided state takes the conjugacy's route).
        The degrees are tried upwards until M_d alone exceeds the least cost
        so far.  Each candidate decides states by its own held-out error, so
        the choice moves cost, not the rule of ``contains``.

        Parameters
        ----------
        family, degree, pairs, held
            As for `fit`; `degree` is the largest tried.
        settles : callable
            ``settles(G, error)``: which rows of guesses G (N, n), NaN where
            not boxed, a query decides from a guess of that error.

        Returns
        -------
        PullbackGuess or None
            The cheapest candidate that settles at least half of the
            held-out states and whose forward map can be measured; None
            when there is none (then no guess pays for itself).
        """
        full = family.count(pairs[0].shape[1], degree)
        tried = []  # (cost, degree, candidate) of the candidates that settle half
        with np.errstate(all="ignore"), one_blas_thread():  # as in `fit`
            for d in range(1, degree + 1):
                if family.count(pairs[0].shape[1], d) >= min(tried, default=(np.inf,))[0]:
                    break
                candidate = _Candidate.fit(family, d, pairs, held)
                if candidate is None:
                    continue
                share = float(np.mean(settles(candidate.guesses, candidate.error)))
                if share >= 0.5:
                    size = candidate.polynomial.basis.size
                    tried.append((size + (1.0 - share) * FALLBACK_COST * full, d, candidate))
            for _, _, candidate in sorted(tried, key=lambda item: item[:2]):
                guess = candidate.completed(pairs, held)
                if guess is not None:
                    return guess
        return None

    def __call__(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Guesses (N, n) for states X (N, n), and the rows inside the box (others NaN)."""
        return _boxed_values(self.polynomial, X)

    def verified(self, X: np.ndarray, G: np.ndarray) -> np.ndarray:
        """Rows of guesses G (N, n) of states X (N, n) that `forward` takes back to X.

        Within `round_trip`, and with G inside the box of `forward`.
        """
        back = self.forward.basis.extent(G) <= 1.0
        ok = np.zeros(X.shape[0], bool)
        ok[back] = self._round_trip(X[back], G[back]) <= self.round_trip
        return ok

    def _round_trip(self, X: np.ndarray, G: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            return row_norm(self.forward(G)[0] - X)


@dataclass(frozen=True, eq=False)
class _Candidate:
    """A guess polynomial of one degree with its held-out guesses and error, no forward map."""

    polynomial: Polynomial
    error: float
    guesses: np.ndarray
    boxed: np.ndarray

    @classmethod
    def fit(cls, family: type[Basis], degree: int, pairs: tuple[np.ndarray, np.ndarray],
            held: tuple[np.ndarray, np.ndarray]) -> _Candidate | None:
        """Least squares on `pairs`, measured on `held` (None: none boxed, or not finite)."""
        X, X0 = pairs
        polynomial = family.on_data(X, degree).least_squares(X, X0)
        guesses, boxed = _boxed_values(polynomial, held[0])
        if not boxed.any():
            return None
        error = float(np.max(row_norm(guesses[boxed] - held[1][boxed])))
        return cls(polynomial, error, guesses, boxed) if np.isfinite(error) else None

    def completed(self, pairs: tuple[np.ndarray, np.ndarray],
                  held: tuple[np.ndarray, np.ndarray]) -> PullbackGuess | None:
        """The `PullbackGuess` with its forward map fitted at the same degree, and measured."""
        X, X0 = pairs
        basis = self.polynomial.basis
        forward = type(basis).on_data(X0, basis.degree).least_squares(X0, X)
        guess = PullbackGuess(self.polynomial, self.error, forward, np.nan)
        back = self.boxed & (forward.basis.extent(self.guesses) <= 1.0)
        if not back.any():
            return None
        trip = float(np.max(guess._round_trip(held[0][back], self.guesses[back])))
        return dataclasses.replace(guess, round_trip=trip) if np.isfinite(trip) else None


def _boxed_values(polynomial: Polynomial, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`polynomial` at the rows of X inside its basis box (others NaN), and those rows."""
    boxed = polynomial.basis.extent(X) <= 1.0
    values = np.full((X.shape[0], polynomial.coef.shape[1]), np.nan)
    values[boxed] = polynomial(X[boxed])[0]
    return values, boxed
