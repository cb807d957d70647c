r"""Nonlinear quarter-car suspension model (Kumar, Umathe, Kelkar 2024).

A chassis (sprung mass :math:`M_s`) rides on a suspension made of a damper
:math:`C` and a spring with a linear and a cubic term; the wheel (unsprung mass
:math:`M_{us}`) rides on the road through a linear tyre spring :math:`K_t`.
With :math:`z_1` the chassis and :math:`z_2` the wheel displacement (upward,
from static equilibrium), the forces of paper eq. (2) are

.. math::

    F_C = C(\dot z_1 - \dot z_2), \qquad
    F_K = K_{s1}(z_1 - z_2) + K_{s2}(z_1 - z_2)^3, \qquad
    F_{K_t} = K_t(z_2 - r),

and with the states of paper Table 1, :math:`x = (z_1, \dot z_1, z_2, \dot z_2)`,
the first-order model of paper eq. (4) with the road height :math:`r` restored
and an optional actuator force :math:`F` between chassis and wheel is

.. math::

    \dot x_1 &= x_2, \\
    M_s \dot x_2 &= -C(x_2 - x_4) - K_{s1}(x_1 - x_3) - K_{s2}(x_1 - x_3)^3 + F, \\
    \dot x_3 &= x_4, \\
    M_{us} \dot x_4 &= C(x_2 - x_4) + K_{s1}(x_1 - x_3) + K_{s2}(x_1 - x_3)^3
                       - K_t(x_3 - r) - F.

Its linearization at the origin is

.. math::

    A = \begin{pmatrix}
        0 & 1 & 0 & 0 \\
        -K_{s1}/M_s & -C/M_s & K_{s1}/M_s & C/M_s \\
        0 & 0 & 0 & 1 \\
        K_{s1}/M_{us} & C/M_{us} & -(K_{s1} + K_t)/M_{us} & -C/M_{us}
    \end{pmatrix}.

Discrepancies in the paper (checked numerically; see ``docs/quarter_car.md``):

(a) The printed eq. (4) multiplies the linear term by :math:`K_{s2}` and the
    cubic one by :math:`K_{s1}`, the reverse of eq. (2) and of Table 2
    (:math:`K_{s1}` = 5700 N/m linear, :math:`K_{s2}` = 100 N/m³ cubic).  This
    module follows eq. (2) and Table 2.
(b) The symbolic A of eq. (20) writes :math:`K_{s2}` where the linear
    coefficient :math:`K_{s1}` is meant (the cubic term has zero slope at the
    origin), and the extracted text lost its minus signs.
(c) The numeric A of eq. (21) has -12.22 = -5700/466.5 and -0.6217 = -290/466.5
    (Table 2's :math:`M_s`) but 114.5, 5.823 and -2825 imply
    :math:`M_{us}` = 5700/114.5 = 49.78, 290/5.823 = 49.80 and
    (135000 + 5700)/2825 = 49.81 kg, not Table 2's 60 kg (which gives 95.00,
    4.833 and -2345).
(d) The printed eigenvalues -2.935 ± 53.007i and -0.287 ± 3.355i belong to
    neither matrix: Table 2 gives -2.441 ± 48.34i and -0.2863 ± 3.414i, the
    printed A of eq. (21) gives -2.936 ± 53.04i and -0.2863 ± 3.414i.

`quarter_car` uses Table 2 throughout.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import control as ct
import numpy as np

from .parameters import check_params, check_values, check_variant, stack_rows

__all__ = ["DEFAULT_PARAMS", "STATE_DESCRIPTIONS", "STATE_NAMES", "STATE_UNITS", "quarter_car"]

#: Paper Table 2: Ms (kg), C (N·s/m), Ks1 (N/m), Ks2 (N/m³), Mus (kg), Kt (N/m).
DEFAULT_PARAMS: Mapping[str, float] = MappingProxyType(
    {"Ms": 466.5, "C": 290.0, "Ks1": 5700.0, "Ks2": 100.0, "Mus": 60.0, "Kt": 135000.0})

#: States of paper Table 1: x1 (m), x2 (m/s), x3 (m), x4 (m/s).
STATE_NAMES: tuple[str, ...] = ("chassis_pos", "chassis_vel", "wheel_pos", "wheel_vel")
#: Units of the states, in the order of `STATE_NAMES`.  `quarter_car` attaches
#: them to its system as the attribute ``state_units``, which koopreach reads
#: (with ``state_labels``) to label plots; see `koopreach.plot.state_axis_labels`.
STATE_UNITS: tuple[str, ...] = ("m", "m/s", "m", "m/s")
#: What the states are (paper Table 1), in the order of `STATE_NAMES`: axis
#: labels for figures in the paper's notation (units are added from `STATE_UNITS`).
STATE_DESCRIPTIONS: tuple[str, ...] = ("$x_1$ chassis displacement", "$x_2$ chassis velocity",
                                       "$x_3$ wheel displacement", "$x_4$ wheel velocity")

#: Parameters that must be strictly positive, with the noun of their message.
_MASSES = {"Ms": "mass", "Mus": "mass"}


def _updfcn(t: float, x: np.ndarray, u: np.ndarray, params: Mapping[str, float]) -> np.ndarray:
    """Evaluate the right-hand side of eq. (4), for one state or a batch.

    Parameters
    ----------
    t : float
        Time (s); unused, the model is time invariant.
    x : ndarray, shape (4,) or (4, N)
        States (m, m/s, m, m/s).
    u : ndarray, shape (m,) or (m, N)
        Road height ``r`` (m) and, if present, actuator force ``F`` (N).
    params : dict
        ``Ms``, ``C``, ``Ks1``, ``Ks2``, ``Mus``, ``Kt`` (units as in `quarter_car`).

    Returns
    -------
    ndarray, shape (4,) or (4, N)
        Time derivatives (m/s, m/s², m/s, m/s²).
    """
    # Checked on every call: python-control passes run-time parameter
    # overrides (params= of a simulation or a koopreach query) only here.
    params = check_values(params, DEFAULT_PARAMS, _MASSES)
    x1, x2, x3, x4 = np.asarray(x, float)
    u = np.asarray(u, float)
    r = u[0]
    force = u[1] if u.shape[0] > 1 else 0.0
    d = x1 - x3
    # Suspension force pulling the chassis down and the wheel up when d > 0.
    # (d * d * d, not d**3: numpy's power is ~15x slower, and this is on every
    # field evaluation of the fits, flows and calibrations.)
    f_susp = params["C"] * (x2 - x4) + params["Ks1"] * d + params["Ks2"] * (d * d * d)
    a_s = (force - f_susp) / params["Ms"]
    a_u = (f_susp - params["Kt"] * (x3 - r) - force) / params["Mus"]
    return stack_rows(x2, a_s, x4, a_u)


def quarter_car(params: Mapping[str, float] | None = None, active: bool = False,
                name: str = "quarter_car") -> ct.NonlinearIOSystem:
    """Nonlinear quarter-car model of paper eq. (4), with road input.

    The update function broadcasts: it accepts states of shape (4,) or (4, N)
    and inputs of shape (m,) or (m, N).

    Parameters
    ----------
    params : dict, optional
        Overrides of the Table 2 defaults, any of ``Ms`` chassis (sprung) mass
        (kg, default 466.5), ``C`` suspension damping (N·s/m, default 290),
        ``Ks1`` linear suspension stiffness (N/m, default 5700), ``Ks2`` cubic
        suspension stiffness (N/m³, default 100), ``Mus`` wheel (unsprung) mass
        (kg, default 60), ``Kt`` tyre stiffness (N/m, default 135000).
    active : bool, optional
        If True, add a second input ``F``, an actuator force (N) acting upward
        on the chassis and downward on the wheel.  Default False.
    name : str, optional
        System name.  Default ``"quarter_car"``.

    Returns
    -------
    control.NonlinearIOSystem
        States and outputs ``chassis_pos`` (m), ``chassis_vel`` (m/s),
        ``wheel_pos`` (m), ``wheel_vel`` (m/s), in the order of paper Table 1;
        inputs ``r`` road height (m) and, if `active`, ``F`` (N).  Its
        attribute ``state_units`` is `STATE_UNITS`, the states' units in the
        order of ``state_labels`` (python-control has no units; koopreach's
        plots read this attribute, and a system of your own may carry one
        too).  Systems built from it, e.g. by ``control.interconnect``, do not
        inherit it.

    Raises
    ------
    ValueError
        If a parameter name is unknown, a mass is not positive, or any value
        is negative or not finite.
    TypeError
        If `active` is not a bool or `name` not a string (or None).
    """
    merged = check_params(params, DEFAULT_PARAMS, _MASSES, "quarter-car")
    check_variant(active, name)
    inputs = ["r", "F"] if active else ["r"]
    sys = ct.nlsys(_updfcn, None, inputs=inputs, outputs=list(STATE_NAMES),
                   states=list(STATE_NAMES), params=merged, name=name)
    sys.state_units = STATE_UNITS
    return sys
