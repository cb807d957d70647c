"""A conjugacy of the paper's quarter car fitted by hand on its forward tube.

Built from the koopman layer only (`fit_eigenfunctions`, `Segment.fit`), so
the koopman tests do not depend on the estimator: 300 data trajectories from a
±12 % shell around the ball (0.5, 0.5, 0, 0), r = 0.34, flowed by DOP853 rtol
1e-10 over 17 times in [0, 0.5] s, degree 5.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from truth import accurate_flow, shell

import koopreach as kr
from koopreach.koopman.basis import LegendreBasis
from koopreach.koopman.conjugacy import Conjugacy, Segment
from koopreach.koopman.eigenfunctions import Eigenfunctions, fit_eigenfunctions
from koopreach.systems.dynamics import vector_field

PAPER_BALL = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
T = 0.5


def start_states() -> np.ndarray:
    """The data trajectories' initial states (300, 4)."""
    return shell(PAPER_BALL.center, 0.34, 300, seed=3, width=0.12)[0]


@lru_cache(maxsize=1)
def paper_fit() -> tuple[Eigenfunctions, Conjugacy]:
    """The eigenfunctions and the one-segment conjugacy over [0, 0.5] s."""
    F = vector_field(kr.quarter_car())
    data = accurate_flow(F, start_states(), np.linspace(0.0, T, 17)).reshape(-1, 4)
    ef, _ = fit_eigenfunctions(F.jacobian(np.zeros(4)), np.zeros(4), data, F(data.T).T,
                               LegendreBasis.on_data(data, 5))
    return ef, Conjugacy(1, (Segment.fit(0.0, T, ef, data),))
