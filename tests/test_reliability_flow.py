"""Issue 9 items 3, 4, 5 and 9 in `koopreach.koopman.flow`.

Non-finite fields and blow-ups give errors naming the trajectory and time
instead of hanging or scipy's raw message; oversized outputs are refused up
front; time-dependent fields are integrated with t.  Truths: exact solutions
(x' = -(1 + t) x, x' = x^2) and `scipy.integrate.solve_ivp` itself.
"""

from __future__ import annotations

import numpy as np
import pytest
from guards import deadline
from scipy.integrate import solve_ivp

import koopreach as kr
from koopreach.koopman.flow import IntegrationError, flow
from koopreach.systems.dynamics import vector_field


def sqrt_field(X):
    """x' = -1, y' = sqrt(x): finite for x >= 0 only."""
    with np.errstate(invalid="ignore"):
        return np.vstack([-np.ones_like(X[0]), np.sqrt(X[0])])


def square(X):
    """x' = x^2: x(t) = x0 / (1 - x0 t) blows up at t = 1 / x0."""
    return X ** 2


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_flow_is_solve_ivp_bit_for_bit(sign):
    # The preallocated loop takes DOP853's steps and interpolation exactly.
    F = vector_field(kr.quarter_car())
    X0 = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3).sample(200, seed=0).T
    ts = sign * np.linspace(0.0, 0.5, 41)
    ref = solve_ivp(lambda t, y: F(y.reshape(4, -1)).reshape(-1), (ts[0], ts[-1]),
                    X0.reshape(-1), method="DOP853", t_eval=ts, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(flow(F, X0, ts), ref.y.reshape(4, 200, ts.size))


def test_nan_at_an_initial_state_raises_instead_of_hanging():
    X0 = np.array([[1.0, -0.5, 0.3], [0.0, 0.0, 0.0]])
    with deadline(60), pytest.raises(
            ValueError, match=r"not finite on trajectory 1 .*x0=\[-0\.5, 0\]\) at t=0 s"):
        flow(sqrt_field, X0, np.linspace(0.0, 0.2, 5))


def test_nan_reached_during_integration_names_trajectory_and_time():
    # Trajectory 1 reaches x < 0 at t = 0.5 s; the others stay in the domain.
    X0 = np.array([[5.0, 0.5, 3.0], [0.0, 0.0, 0.0]])
    with deadline(60), pytest.raises(ValueError, match="not finite on trajectory 1 ") as err:
        flow(sqrt_field, X0, np.linspace(0.0, 1.0, 5))
    t = float(str(err.value).split("at t=")[1].split(" s")[0])
    assert 0.45 < t <= 0.5 + 1e-9  # the first stage state past x = 0


def test_blow_up_names_the_trajectories():
    # Blow-up times 1/x0 = 2, 1, 0.5 s; the horizon 0.75 s is passed by trajectory 2 only.
    X0 = np.array([[0.5, 1.0, 2.0]])
    with pytest.raises(IntegrationError, match="1 of 3 trajectories blow up") as err:
        flow(square, X0, np.linspace(0.0, 0.75, 4))
    assert isinstance(err.value, RuntimeError)
    assert err.value.trajectories == (2,)
    assert err.value.t == pytest.approx(0.5, abs=1e-6)
    assert "from x0=[2]" in str(err.value) and "horizon shorter than 0.5 s" in str(err.value)
    assert "Required step size" not in str(err.value)


@pytest.mark.parametrize("power, t_blow", [(4, 1 / 3), (8, 1 / 7)])
def test_slow_blow_ups_are_named_too(power, t_blow):
    # x' = x^p from 1 blows up at 1/(p-1) while |x| is still modest (x^4: about 5e4
    # when the step size collapses); the trajectory at rest at 0 is not at fault.
    with pytest.raises(IntegrationError, match="1 of 2 trajectories blow up") as err:
        flow(lambda X: X ** power, np.array([[1.0, 0.0]]), [0.0, 1.0])
    assert err.value.trajectories == (0,)
    assert err.value.t == pytest.approx(t_blow, rel=1e-6)


def test_escape_past_overflow_at_a_loose_tolerance_is_a_blow_up():
    """At rtol 1e-3 a step of x' = x³ lands where f overflows before the step size collapses.

    Before: a ValueError about the update function's domain.
    """
    with pytest.raises(IntegrationError, match="1 of 2 trajectories escape to infinity") as err:
        flow(lambda X: X * X * X, np.array([[1.023, 0.0]]), np.linspace(0.0, 5.0, 33),
             rtol=1e-3, atol=1e-6)
    assert err.value.trajectories == (0,)
    assert 0.47 < err.value.t < 1.0  # blow-up at 1/(2·1.023²) = 0.478 s


def test_non_finite_initial_state():
    with pytest.raises(ValueError, match=r"X0 must be finite; trajectories 1"):
        flow(square, np.array([[0.1, np.nan]]), [0.0, 1.0])


def test_output_size_is_refused_up_front(monkeypatch):
    calls = []

    def field(X):
        calls.append(1)
        return -X

    assert kr.config.defaults["flow.max_output_bytes"] == 2 * 1024 ** 3
    # 2 x 100 x 1000 float64 = 1.6 MB against a limit lowered to 1 MB.
    monkeypatch.setitem(kr.config.defaults, "flow.max_output_bytes", 10 ** 6)
    with pytest.raises(ValueError, match=r"0.00149 GiB \(2 x 100 x 1000 states x "
                                         r"trajectories x times x 8 bytes\).*fewer output"):
        flow(field, np.ones((2, 100)), np.linspace(0.0, 1.0, 1000))
    assert not calls  # refused before integrating
    # Within the limit the same call runs.
    Y = flow(field, np.ones((2, 100)), np.linspace(0.0, 1.0, 500))
    np.testing.assert_allclose(Y[:, :, -1], np.exp(-1.0), rtol=1e-9)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_time_dependent_field(sign):
    # x' = -(1 + t) x: x(t) = x0 exp(-(t + t^2 / 2)), forward and backward.
    X0 = np.array([[0.5, 1.0, -2.0]])
    ts = sign * np.linspace(0.0, 1.0, 11)
    Y = flow(lambda t, X: -(1.0 + t) * X, X0, ts, time_dependent=True)
    exact = X0[:, :, None] * np.exp(-(ts + ts ** 2 / 2))
    np.testing.assert_allclose(Y, exact, rtol=1e-8)


def test_flow_arguments():
    with pytest.raises(ValueError, match="strictly increasing or strictly decreasing"):
        flow(square, np.array([[0.1]]), [0.0, 0.5, 0.2])
    with deadline(60), pytest.raises(ValueError, match="timepts must be finite"):
        flow(square, np.array([[0.1]]), [0.0, np.inf])  # would integrate forever
    with pytest.raises(ValueError, match=r"X0 must have shape \(n, N\)"):
        flow(square, np.array([0.1, 0.2]), [0.0, 1.0])


def test_per_trajectory_output_times_match_solve_ivp():
    """timepts of shape (N, T): each column at its own times, as solve_ivp per trajectory;
    a common grid given per row is the (T,) call bit for bit."""
    A = np.array([[-0.5, 2.0], [-2.0, -0.5]])

    def field(X):
        return A @ X - 0.1 * X**3

    rng = np.random.default_rng(0)
    X0 = rng.normal(size=(2, 40))
    times = np.sort(rng.uniform(0, 2, (40, 6)), axis=1)
    times[:, 0] = 0.0
    times[5, 3] = times[5, 2]  # repeated times are allowed
    Y = flow(field, X0, times, rtol=1e-11, atol=1e-13)
    for j in range(40):
        sol = solve_ivp(lambda t, x: field(x[:, None])[:, 0], (0, times[j, -1]), X0[:, j],
                        t_eval=np.unique(times[j]), method="DOP853", rtol=1e-12, atol=1e-14)
        want = sol.y[:, np.searchsorted(np.unique(times[j]), times[j])]
        np.testing.assert_allclose(Y[:, j], want, rtol=0, atol=1e-9)
    grid = np.linspace(0, 2, 7)
    assert np.array_equal(flow(field, X0, grid), flow(field, X0, np.tile(grid, (40, 1))))
    with pytest.raises(ValueError, match="non-decreasing"):
        flow(field, X0, times[:, ::-1])
    with pytest.raises(ValueError, match="one per trajectory"):
        flow(field, X0, times[:3])


def test_integration_errors_survive_pickling():
    """Review: a union member's IntegrationError raised in a process pool's worker reached
    the caller as a BrokenProcessPool (its __init__ takes three arguments)."""
    import pickle

    err = pickle.loads(pickle.dumps(IntegrationError("blew up", 1.5, (3, 4))))
    assert str(err) == "blew up" and err.t == 1.5 and err.trajectories == (3, 4)
