"""Tunable settings of koopreach, in one documented place.

Like python-control's ``control.config.defaults``, `defaults` is a plain
dictionary read at call time, so a change applies to every later fit and
query::

    import koopreach as kr
    kr.config.defaults["fit.shell_margin"] = 0.2

Fits are cached by every setting that changes them, these included, so a
changed value is never silently ignored.  `reset_defaults` restores the
values below.  Units: times in s; "relative" values are fractions of a set's
size (half the smallest side of its bounds) unless stated.

Systems and integration (`koopreach.systems.dynamics`, `koopreach.koopman.flow`)
    ``dynamics.time_probes`` ((0.37, -2.3, 1.9, 13.7, 997.1))
        Offsets (s) from a field's own time at which `VectorField.autonomous`
        compares the update function with its value there: irregular, of both
        signs and up to ~1e3 s, so that periodic, ramp and switched
        dependences on t are seen.
    ``dynamics.time_rtol`` (1e-9)
        Relative difference of f between two times below which f is taken to
        be independent of t (rounding in ``0 * t`` style terms).
    ``flow.max_output_bytes`` (2 GiB)
        Largest output `koopreach.koopman.flow.flow` and `simulate_tube`
        allocate (n·N·T float64 values); it is the integration's peak memory
        too, so larger requests are refused up front with the estimate.

Fit (`koopreach.KoopmanReach`)
    ``fit.shell_margin`` (0.12)
        Half-width of the shell of initial states around the set's boundary
        that data trajectories start from, relative to the set's extent along
        each normal.
    ``fit.boundary_fraction`` (0.7)
        Fraction of the data trajectories starting in that shell (the rest
        start inside the set): the sign of the level near the boundary decides
        membership.
    ``fit.n_validation`` (256)
        Trajectories from the set's boundary that validate a fit (never fitted).
    ``fit.trajectories`` ((300, 1500, 2))
        Data trajectories per fit: ``clip(per_term · M, low, high)`` for a
        basis of M terms, first for the first degree of the ladder; more are
        added when the fit climbs to a larger basis (``n_trajectories``
        overrides).
    ``fit.timepts`` ((33, 16))
        Time grid of the data: at least the first number of points, and the
        second per period of the fastest eigenvalue.
    ``fit.points_per_term`` ((25, 12, 8000))
        Data states of one segment's least squares for a basis of M terms:
        ``max(few·M, min(many·M, cap))`` for ``(many, few, cap)``, so 25 per
        term up to 8000 states and never fewer than 12 per term.  Large
        bases need fewer per term, and their Gram matrix costs
        ``states · (2M)²``: on the 16-state chain (M = 969), 12 per term fit
        as well as 25 in half the time.  A single integer (the former
        setting, 25) means that many per term.
    ``fit.holdout`` (0.15)
        Fraction of a segment's data held out to measure the PDE residual.
    ``fit.degrees`` ({1: (9, 13), 2: (7, 11), 3: (5, 7), 4: (5, 7)})
        Degree ladder of the refinement by state dimension; larger systems
        use ``fit.degrees_large``.
    ``fit.degrees_large`` ((3, 5))
        Degree ladder for more than four states.
    ``fit.bisect_first_growth`` (4.0)
        The refinement bisects the horizon at a degree before trying the next
        one when the next degree's basis is more than this many times larger
        (degree 3 → 5 multiplies it by (n+5)(n+4)/20, 7.8× at n = 8; two
        segments only double the cost); otherwise it raises the degree first.
    ``fit.route`` ("ridge")
        Solve of the eigenfunction fit: ``"ridge"`` (Cholesky on every basis
        member) or ``"l1"`` (the sparse ℓ1 QP through the ``solver`` backend
        of `koopreach.KoopmanReach`; see docs/method.md §2).
    ``fit.bisection_gain`` (0.8)
        Bisection of the horizon stops when three bisections did not bring
        the boundary error below this fraction of its value before them.
    ``fit.warn_factor`` (4.0)
        `AccuracyWarning` when the boundary error exceeds this times ``tol``.
    ``fit.flow_tolerances`` ((1e-8, 1e-10))
        Loosest DOP853 (rtol, atol) of the validation trajectories, which
        measure the fitted flow map's error: a fit with ``tol`` uses at most
        ``1e-4·tol`` (atol in the same ratio), so the flow's own error stays
        far below the error it measures.  For a broadcasting update
        function the first data trajectories are integrated in the same
        solve (at a few hundred states DOP853's cost is per step, not per
        state).
    ``fit.data_tolerances`` ((1e-4, 1e-7))
        DOP853 (rtol, atol) of the other data trajectories (those of a field
        evaluated state by state, whose cost is per state, and those a fit
        adds when it climbs to a larger basis): the fit needs the field only
        at the states they visit, not accurate trajectories.

Queries (`koopreach.ReachableSet`, `koopreach.ProjectedSet`)
    ``query.trust_level`` (0.25)
        States with a level up to this (a ball's ±12 % shell) whose inverse
        failed or left the fitted region raise `AccuracyWarning`; farther out
        the sign is not in doubt.
    ``query.bounds_pad`` (0.05)
        Padding of a reachable set's bounds, relative to the data's extent.
    ``query.guess_safety`` (10)
        `ReachableSet.contains` decides a state from the flow map's inverse
        guess, without Newton's method, when its level is farther from 0 than
        the base set's `Set.level_slack` over this many times the guess's
        largest error on held-out states (`Segment.guess_error`); 0 polishes
        every state.
    ``query.pullback_guess`` (20)
        A reachable set fits its pull-back at its time as one polynomial
        (`koopreach.koopman.guess.PullbackGuess`, on 24 pairs per basis
        term) once its `ReachableSet.contains` queries reach this many
        states per pair (in one query or several), and keeps it: it then
        decides states from one polynomial evaluation instead of two, under
        the same ``query.guess_safety`` rule.  0 never fits it.
    ``projection.trust_level`` (0.1)
        Minima of a projection up to this level are evaluated once more with
        warnings enabled; it must not exceed ``query.trust_level``.

Unions over parameter intervals (`koopreach.reach_union`)
    ``union.tol`` (1e-3), ``union.support_tol`` (0.01), ``union.max_members`` (128),
    ``union.n_boundary`` (600)
        Convergence tolerances, relative to the base set's size: the
        leave-one-out interpolation error of the interpolated union's
        pre-images, and the support criterion's unresolved support; the member
        budget; the base-set boundary states measuring the interpolation.

Support functions (`koopreach.Set.support`)
    ``support.n_candidates`` (4000), ``support.n_starts`` (6),
    ``support.start_separation`` (0.25), ``support.fd_step`` (1e-6)
        Boundary samples scored for starting points, local searches, their
        least separation (relative to the set's largest half-side) and the
        central-difference step of a flow map (relative to the base set).
"""

from __future__ import annotations

import copy
from typing import Any

__all__ = ["defaults", "reset_defaults", "fit_settings"]

_DEFAULTS: dict[str, Any] = {
    "dynamics.time_probes": (0.37, -2.3, 1.9, 13.7, 997.1),
    "dynamics.time_rtol": 1e-9,
    "flow.max_output_bytes": 2 * 1024**3,
    "fit.shell_margin": 0.12,
    "fit.boundary_fraction": 0.7,
    "fit.n_validation": 256,
    "fit.trajectories": (300, 1500, 2),
    "fit.timepts": (33, 16),
    "fit.points_per_term": (25, 12, 8000),
    "fit.holdout": 0.15,
    "fit.degrees": {1: (9, 13), 2: (7, 11), 3: (5, 7), 4: (5, 7)},
    "fit.degrees_large": (3, 5),
    "fit.bisect_first_growth": 4.0,
    "fit.route": "ridge",
    "fit.bisection_gain": 0.8,
    "fit.warn_factor": 4.0,
    "fit.flow_tolerances": (1e-8, 1e-10),
    "fit.data_tolerances": (1e-4, 1e-7),
    "query.trust_level": 0.25,
    "query.bounds_pad": 0.05,
    "query.guess_safety": 10.0,
    "query.pullback_guess": 20,
    "projection.trust_level": 0.1,
    "union.tol": 1e-3,
    "union.support_tol": 0.01,
    "union.max_members": 128,
    "union.n_boundary": 600,
    "support.n_candidates": 4000,
    "support.n_starts": 6,
    "support.start_separation": 0.25,
    "support.fd_step": 1e-6,
}

#: The settings in force; see the module docstring.
defaults: dict[str, Any] = copy.deepcopy(_DEFAULTS)


def reset_defaults() -> None:
    """Restore every setting of `defaults` to its documented value."""
    defaults.clear()
    defaults.update(copy.deepcopy(_DEFAULTS))


def fit_settings() -> tuple:
    """The ``fit.*`` settings in force as a hashable key (for the fit cache)."""
    def frozen(v: Any) -> Any:
        return tuple(sorted(v.items())) if isinstance(v, dict) else v

    return tuple(sorted((k, frozen(v)) for k, v in defaults.items() if k.startswith("fit.")))
